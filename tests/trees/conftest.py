"""Fixtures: two real Zenoh sessions on loopback and a driver-like peer serving the robot keys.

The controller side of every test is the real behaviour ticked by py_trees; the other side
is a queryable that validates requests with `cell.bus.messages` and answers the way
`drivers/peer.py` does (`{"ok": true, "duration", "state"}`, `{"ok": true, "width",
"holding"}`, or `{"ok": false, "error": {...}}`), with scripted delays, errors or silence.
"""

from __future__ import annotations

import re
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import py_trees
import pytest
import zenoh
from py_trees.common import Status

from cell.bus import keys
from cell.bus.client import request, wait_alive
from cell.bus.codec import JSON, BusError, decode_object, encode, error_reply
from cell.bus.messages import GripperRequest, MoveRequest, parse
from cell.bus.session import open_session
from cell.config import BusSection, CellConfig
from trees import board
from trees.bus_action import Context

HOME = [0.0, 0.35, 0.0, -1.6, 0.0, 1.2, 0.0]
PING = "test/ping"  # a key the fake driver answers at once (see `flush`)
Reply = tuple[bytes, bytes | None]  # payload and attachment of one reply
FRAME_W, FRAME_H = 8, 6  # a tiny frame: the fake camera's pixels are never looked at


@dataclass
class Bus:
    """Two peers on loopback: `driver` listens (like `cell sim`), `control` connects."""

    driver: zenoh.Session
    control: zenoh.Session


@dataclass
class Answer:
    """How the fake driver answers one request (scripted per key, in order)."""

    delay: float = 0.0  # s before the reply
    error: str | None = None  # answer {"ok": false, "error": {"code": error, ...}}
    message: str = "scripted failure"
    duration: float | None = None  # robot/move: the reply's duration (default move_s)
    silent: bool = False  # hold the query: answered (as scripted) by `release()`, else dropped
    contact_z: float | None = None  # robot/move: a guarded motion stopped on contact at this TCP z


@dataclass
class FakeDriver:
    """Serves robot/move, robot/gripper and camera/capture like the sim driver peer."""

    session: zenoh.Session
    cfg: CellConfig
    move_s: float = 0.25
    hold_on_close: bool = True
    held_width: float | None = None  # the width a close that holds reports (default: diameter)
    close_widths: list[float] = field(default_factory=list)  # the next closes' widths, in turn
    moves: list[dict[str, Any]] = field(default_factory=list)  # every robot/move body received
    grips: list[dict[str, Any]] = field(default_factory=list)  # every robot/gripper body
    captures: int = 0
    holding: bool = False
    _script: dict[str, deque[Answer]] = field(default_factory=dict)
    _held: list[tuple[zenoh.Query, Callable[[], Reply]]] = field(default_factory=list)
    _timers: list[threading.Timer] = field(default_factory=list)
    _decls: list[Any] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> FakeDriver:
        """Declare the queryables, then the `alive/driver` token (as the driver does)."""
        k = lambda suffix: keys.key(self.cfg.cell.id, suffix)  # noqa: E731
        for suffix, handler in (
            (keys.ROBOT_MOVE, self._on_move),
            (keys.ROBOT_GRIPPER, self._on_gripper),
            (keys.CAMERA_CAPTURE, self._on_capture),
            (PING, lambda payload, answer: {"ok": True}),
        ):
            self._decls.append(self.session.declare_queryable(k(suffix), self._serving(handler)))
        self._decls.append(
            self.session.liveliness().declare_token(keys.alive(self.cfg.cell.id, "driver"))
        )
        return self

    def script(self, suffix: str, *answers: Answer) -> None:
        """Answer the next requests on `suffix` as given (then normally)."""
        with self._lock:
            self._script.setdefault(suffix, deque()).extend(answers)

    def release(self) -> int:
        """Answer the held (silent) queries now, as scripted; how many there were."""
        with self._lock:
            held, self._held = self._held, []
        for query, reply in held:
            self._reply(query, reply())
        return len(held)

    def sent(self) -> None:
        """Wait until every delayed reply has been sent."""
        for t in self._timers:
            t.join(timeout=5.0)

    def close(self) -> None:
        """Let pending replies go, drop held queries, undeclare."""
        self.sent()
        for q, _ in self._held:
            q.drop()
        self._held.clear()
        for d in reversed(self._decls):
            d.undeclare()

    # -- serving -------------------------------------------------------------------------
    def _serving(self, handler: Any) -> Callable[[zenoh.Query], None]:
        return lambda query: self._serve(query, handler)

    def _serve(self, query: zenoh.Query, handler: Any) -> None:
        suffix = str(query.key_expr).split("/", 2)[2]
        with self._lock:
            queue = self._script.get(suffix)
            answer = queue.popleft() if queue else Answer()
        payload = query.payload.to_bytes() if query.payload is not None else None
        received = {keys.ROBOT_MOVE: self.moves, keys.ROBOT_GRIPPER: self.grips}.get(suffix)
        if received is not None and payload:
            received.append(decode_object(payload))
        if answer.silent:
            with self._lock:
                self._held.append((query, lambda: self._answer(payload, answer, handler)))
            return
        reply = self._answer(payload, answer, handler)
        if answer.delay <= 0:
            self._reply(query, reply)
            return
        timer = threading.Timer(answer.delay, self._reply, args=(query, reply))
        self._timers.append(timer)
        timer.start()

    @staticmethod
    def _answer(payload: bytes | None, answer: Answer, handler: Any) -> Reply:
        try:
            body = (
                error_reply(answer.error, answer.message)
                if answer.error
                else handler(payload, answer)
            )
        except BusError as exc:
            body = exc.reply()
        return (encode(body), None) if isinstance(body, dict) else body

    @staticmethod
    def _reply(query: zenoh.Query, reply: Reply) -> None:
        payload, attachment = reply
        if attachment is None:
            query.reply(query.key_expr, payload, encoding=JSON)
        else:
            query.reply(query.key_expr, payload, attachment=attachment)
        query.drop()

    def _state(self) -> dict[str, Any]:
        width = self.cfg.robot.gripper_max_width if not self.holding else self.cfg.pellet.diameter
        return {
            "stamp": time.monotonic(),
            "q": HOME,
            "qd": [0.0] * 7,
            "tcp": [0.0, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0],
            "gripper": {"width": width, "holding": self.holding},
            "mode": "idle",
        }

    def _on_move(self, payload: bytes | None, answer: Answer) -> dict[str, Any]:
        req = parse(MoveRequest, payload)  # refuses what the real driver refuses
        if req.pose is not None:
            box = self.cfg.robot.workspace
            inside = zip(box.min, req.pose[:3], box.max, strict=True)
            if not all(lo <= v <= hi for lo, v, hi in inside):
                raise BusError("outside_workspace", f"pose: {req.pose[:3]} is outside the box")
        duration = self.move_s if answer.duration is None else answer.duration
        out = {"ok": True, "duration": duration, "state": self._state()}
        if answer.contact_z is not None and req.pose is not None:
            out["contact"] = {"wrench": [0.0, 0.0, 12.0, 0.0, 0.0, 0.0],
                              "tcp": [*req.pose[:2], answer.contact_z, *req.pose[3:]]}
        return out

    def _on_gripper(self, payload: bytes | None, answer: Answer) -> dict[str, Any]:
        req = parse(GripperRequest, payload)
        self.holding = req.command == "close" and self.hold_on_close
        held = self.cfg.pellet.diameter if self.held_width is None else self.held_width
        if req.command == "close" and self.close_widths:
            held = self.close_widths.pop(0)
        width = held if self.holding else 0.0
        if req.command == "open":
            width = self.cfg.robot.gripper_max_width
        return {"ok": True, "width": width, "holding": self.holding}

    def _on_capture(self, payload: bytes | None, answer: Answer) -> tuple[bytes, bytes]:
        header = {
            "frame_id": self.captures,
            "stamp": time.monotonic(),
            "width": FRAME_W,
            "height": FRAME_H,
            "encoding": "rgb8",
            "T_world_flange": [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0.5, 0, 0, 0, 1.0],
        }
        self.captures += 1
        return bytes(FRAME_W * FRAME_H * 3), encode(header)


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="package")
def bus() -> Iterator[Bus]:
    """Two real Zenoh peers on a free loopback port, shared by the tests of tests/trees."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    driver = open_session(BusSection(listen=[endpoint]), listen=True)
    control = open_session(BusSection(listen=[], connect=[endpoint]))
    yield Bus(driver, control)
    control.close()
    driver.close()


@pytest.fixture(autouse=True)
def blackboard() -> Iterator[None]:
    """A clean blackboard for every test (py_trees keeps one per process)."""
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


@pytest.fixture()
def cfg(request: pytest.FixtureRequest) -> CellConfig:
    """The default config with a cell id of this test's own: no two tests share a key."""
    cell_id = re.sub(r"[^A-Za-z0-9_\-]", "_", request.node.name)[:60]
    return CellConfig.model_validate({"cell": {"id": cell_id}})


@pytest.fixture()
def events() -> list[dict[str, Any]]:
    """Every event the behaviours emit, in order."""
    return []


@pytest.fixture()
def ctx(bus: Bus, cfg: CellConfig, events: list[dict[str, Any]]) -> Context:
    """The controller side's Context: the connecting session, the config, an event sink."""
    return Context(bus.control, cfg, events=lambda kind, **f: events.append({"kind": kind, **f}))


@pytest.fixture()
def driver(bus: Bus, cfg: CellConfig) -> Iterator[FakeDriver]:
    """A driver-like peer on the listening session; the controller side sees its token."""
    drv = FakeDriver(bus.driver, cfg).start()
    assert wait_alive(bus.control, keys.alive(cfg.cell.id, "driver"), timeout=5.0)
    yield drv
    drv.close()


def make_tree(root: py_trees.behaviour.Behaviour, ctx: Context) -> py_trees.trees.BehaviourTree:
    """A tree set up the way cell/control.py sets it up."""
    tree = py_trees.trees.BehaviourTree(root)
    tree.setup(timeout=5.0, context=ctx)
    return tree


def tick_until_done(
    tree: py_trees.trees.BehaviourTree, timeout: float = 5.0, period: float = 0.005
) -> Status:
    """Tick until the root leaves RUNNING; fail the test past `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        tree.tick()
        if tree.root.status != Status.RUNNING:
            return tree.root.status
        if time.monotonic() > deadline:
            raise AssertionError(f"{tree.root.name} still RUNNING after {timeout} s")
        time.sleep(period)


def tick_until(
    tree: py_trees.trees.BehaviourTree, done: Callable[[], bool], timeout: float = 5.0,
    period: float = 0.005,
) -> None:
    """Tick until `done()` holds (e.g. a request reached the driver); fail past `timeout`."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise AssertionError(f"{tree.root.name}: condition not met after {timeout} s")
        tree.tick()
        time.sleep(period)


def wait_for(done: Callable[[], bool], timeout: float = 5.0, period: float = 0.005) -> None:
    """Wait until `done()` holds (a sample or a token arrived); fail past `timeout`."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met after {timeout} s")
        time.sleep(period)


def flush(session: zenoh.Session, cfg: CellConfig) -> None:
    """Return once every reply the fake driver sent before now has reached `session`.

    The driver's replies travel in order over the one link between the two peers, so
    the reply to this ping comes after all of them.
    """
    request(session, keys.key(cfg.cell.id, PING), timeout=5.0)


def bb_get(key: str) -> Any:
    """A blackboard value by absolute key (None when unset)."""
    try:
        return py_trees.blackboard.Blackboard.get(key)
    except KeyError:
        return None


def last_error(field: str) -> Any:
    """A field (stage, code, message) of the last failure on the blackboard, or None."""
    error = bb_get(board.ERROR.path)
    return getattr(error, field) if error is not None else None
