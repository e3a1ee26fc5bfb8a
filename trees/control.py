"""`cell control`: the cell controller — ticks the tree, publishes snapshots, events, metrics."""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import py_trees
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.messages import RobotState
from cell.bus.pool import WorkerPool
from cell.bus.session import open_session, track_alive
from cell.config import CellConfig
from trees import board
from trees.bus_action import Context
from trees.factory import create_root
from trees.report import RunReport, stage_of

logger = logging.getLogger(__name__)

METRICS_PERIOD_S = 1.0
BULKY = {"path", "pellets", "plan", "reasons"}  # event fields too long for the log line


def tree_dict(node: py_trees.behaviour.Behaviour) -> dict[str, Any]:
    """A behaviour and its children as plain data."""
    out: dict[str, Any] = {
        "name": node.name,
        "type": type(node).__name__,
        "status": node.status.value,
        "feedback": node.feedback_message,
    }
    children = getattr(node, "children", None)
    if children:
        out["children"] = [tree_dict(c) for c in children]
    return out


class Controller:
    """Owns the tree and its bus side; the scheduler ticks at `tree.tick_hz`."""

    def __init__(
        self, cfg: CellConfig, session: zenoh.Session, events_file: Path | None = None
    ) -> None:
        self.cfg = cfg
        self.session = session
        # every event also as a JSON line: a record of the run nobody had to subscribe to
        self._events_file = events_file.open("a", buffering=1) if events_file else None
        k = lambda suffix: keys.key(cfg.cell.id, suffix)  # noqa: E731
        self._events = session.declare_publisher(k(keys.EVENTS), encoding=JSON)
        self._snapshots = session.declare_publisher(k(keys.TREE_SNAPSHOT), encoding=JSON)
        self._metrics = session.declare_publisher(k(keys.METRICS), encoding=JSON)
        self.report = RunReport(cfg)
        self.pool = WorkerPool()
        # a reply wakes the scheduler: the stage waiting for it goes on at once, not at the
        # next tick (half a tick of every motion, gripper and perception request)
        self.wake = threading.Event()
        self.ctx = Context(session, cfg, events=self.emit, timing=self.report, pool=self.pool,
                           wake=self.wake)
        self.root = create_root(cfg)
        self.tree = py_trees.trees.BehaviourTree(self.root)
        self.bb = py_trees.blackboard.Client(name="controller")
        board.register(self.bb, writes=(board.ALIVE, board.ROBOT_STATE, board.HALTED))
        board.ALIVE.write(self.bb, set())
        board.HALTED.write(self.bb, False)
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._state: dict[str, Any] | None = None
        self.bad_states = 0  # robot/state samples dropped as malformed
        self._estop = False
        self._state_sub = session.declare_subscriber(k(keys.ROBOT_STATE), self._on_state)
        self._live_sub = session.liveliness().declare_subscriber(
            k(f"{keys.ALIVE}/**"), self._on_alive, history=True
        )
        self._token = session.liveliness().declare_token(keys.alive(cfg.cell.id, "controller"))
        self._last_snapshot: tuple[str, bool] = ("", False)
        self._started = time.monotonic()
        self.tree.setup(timeout=30.0, context=self.ctx)

    # -- bus callbacks (zenoh threads) -------------------------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        """A robot/state sample, validated as the driver publishes it; a bad one is dropped
        and counted (the controller keeps the last good state)."""
        try:
            state = RobotState.model_validate_json(sample.payload.to_bytes(), strict=True)
        except ValueError as exc:
            with self._lock:
                self.bad_states += 1
                first = self.bad_states == 1
            if first:
                logger.warning("dropped a malformed robot/state sample: %s",
                               str(exc).splitlines()[0])
            return
        with self._lock:
            self._state = state.model_dump(mode="json")
            self._estop = state.mode == "estop"

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            name, present = track_alive(
                self._alive, sample, keys.key(self.cfg.cell.id, f"{keys.ALIVE}/")
            )
        self.pool.seen(name, present)
        if not present:
            logger.warning("peer gone: %s", name)

    # -- publishing --------------------------------------------------------------------------
    def emit(self, kind: str, **fields: Any) -> None:
        """Publish one event and let the run report see it."""
        event = self.report.event(kind, **fields)
        payload = encode(event)
        self._events.put(payload)
        if self._events_file is not None:
            self._events_file.write(payload.decode() + "\n")
        logger.info("event %s %s", kind, {k: v for k, v in fields.items() if k not in BULKY})

    def _snapshot(self, halted: bool) -> None:
        text = py_trees.display.unicode_tree(self.root, show_status=True)
        if (text, halted) == self._last_snapshot:
            return
        self._last_snapshot = (text, halted)
        self._snapshots.put(
            encode(
                {
                    "tick": self.tree.count,
                    "status": self.root.status.value,
                    "halted": halted,
                    "tree": tree_dict(self.root),
                    "text": text,
                }
            )
        )

    def _publish_metrics(self) -> None:
        metrics = self.report.metrics(time.monotonic() - self._started)
        self._metrics.put(encode({**metrics, "dropped_states": self.bad_states}))

    # -- the scheduler -----------------------------------------------------------------------
    def run(self, stop: threading.Event) -> Status:
        """Tick until the tree finishes (or `stop`); e-stop halts ticking until release.

        The tree ticks at `tree.tick_hz`, and at once when a reply it waits for comes.
        """
        period = 1.0 / self.cfg.tree.tick_hz
        next_tick = time.monotonic()
        next_metrics = next_tick
        halted = False
        while not stop.is_set():
            with self._lock:
                board.ALIVE.write(self.bb, set(self._alive))
                estop = self._estop
                if self._state is not None:
                    board.ROBOT_STATE.write(self.bb, self._state)
                    self.report.on_state(float(self._state.get("stamp", 0.0)))
            if estop != halted:
                halted = estop
                board.HALTED.write(self.bb, halted)
                self.emit("estop" if halted else "resume")
            tip = self.root.tip()
            self.report.on_tick("waiting" if halted else stage_of(tip),
                                "halted" if halted else tip.name if tip is not None else None)
            self.wake.clear()  # a reply from here on wakes the next tick
            if not halted:
                self.tree.tick()
            self._snapshot(halted)
            now = time.monotonic()
            if now >= next_metrics:
                self._publish_metrics()
                next_metrics = now + METRICS_PERIOD_S
            if self.root.status in (Status.SUCCESS, Status.FAILURE):
                break
            next_tick += period
            self.wake.wait(max(0.0, next_tick - time.monotonic()))  # a reply ticks at once
            next_tick = max(next_tick, time.monotonic() - period)
        status = self.root.status
        self.emit("done", status=status.value)
        self._publish_metrics()
        return status

    def close(self) -> None:
        """Stop the tree and undeclare."""
        self.tree.interrupt()
        self._token.undeclare()
        if self._events_file is not None:
            self._events_file.close()


def main(
    cfg: CellConfig, stop: threading.Event, report: str | None = None, events: str | None = None
) -> int:
    """Run the controller until the job is done; exit 0 on success."""
    with open_session(cfg.bus, listen=False, role="control") as session:
        controller = Controller(cfg, session, Path(events) if events else None)
        try:
            status = controller.run(stop)
        finally:
            controller.close()
        if report:
            Path(report).write_text(json.dumps(controller.report.report(), indent=2))
        time.sleep(0.2)  # let the last events leave
    return 0 if status == Status.SUCCESS else 1
