"""The run report: what happened to every pellet, counts and timings, from the events."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import py_trees

from cell.config import CellConfig
from trees.motion import Gripper

# where a placed pellet's cycle went: sim time from the previous placement (or the first
# look) to this one, by what the tree was doing (`stage_of` the running behaviour)
STAGES = ("view_move", "capture", "perception", "planning", "push", "pick", "changeover",
          "place", "gripper", "waiting")
STAGE_OF = {  # a behaviour (or its first ancestor named here) -> its stage
    "ToPickView": "view_move", "ToSideView": "view_move", "Capture": "capture",
    "Detect": "perception",
    "Plan": "planning", "PushThenLook": "push", "Pick": "pick", "ChangeOver": "changeover",
    "Place": "place", "Verify": "place", "UntilClear": "waiting",
}


def stage_of(node: py_trees.behaviour.Behaviour | None) -> str | None:
    """The cycle stage a running behaviour belongs to; None before the cycles (start-up).

    A gripper command is `gripper` wherever it is; anything else in the loop that none of
    the stages above holds (a condition between them) is `waiting`.
    """
    if isinstance(node, Gripper):
        return "gripper"
    while node is not None:
        if node.name in STAGE_OF:
            return STAGE_OF[node.name]
        node = node.parent
    return None


CONFIRMED = 3  # looks that saw a track: a pellet, not a false detection


@dataclass
class PelletRecord:
    """One pellet's line in the report, as the events tell it."""

    id: int
    initial_state: str
    position: list[float]
    attempts: int = 0
    pushes: int = 0
    changeover: bool = False
    # placed | failed | skipped; pending while the run goes on; unconfirmed = a false detection
    result: str = "pending"
    cycle_time_s: float | None = None
    started_sim: float | None = None
    seen: int = 0
    detail: str = ""
    breakdown_s: dict[str, float] | None = None  # its cycle by stage (placed pellets)
    lost: bool = False  # failed for being unseen: a later sighting puts it back in play


@dataclass
class RunReport:
    """The run as its events tell it: per-pellet results, counts, timings, the JSON report.

    It listens to `events` (the controller feeds it every event it publishes, and anyone
    could rebuild it from the bus) and to the timings of `trees.bus_action.Timing`; it
    never reads the controller's state.
    """

    cfg: CellConfig
    pellets: dict[int, PelletRecord] = field(default_factory=dict)
    current: int | None = None
    sim_time: float = 0.0
    sim_start: float | None = None
    wall_start: float = field(default_factory=time.monotonic)
    perception_ms: list[float] = field(default_factory=list)
    frames_by_worker: dict[str, int] = field(default_factory=dict)  # the pool's spread
    motion_s: float = 0.0
    min_motion_s: float = 0.0
    moves: int = 0
    retries: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    held: bool = False  # the current pellet is in the gripper (pick.done seen)
    stage_s: dict[str, float] = field(default_factory=dict)  # since the last placement
    behaviour_s: dict[str, float] = field(default_factory=dict)  # whole run, by running leaf
    _stage: str | None = None  # what ran since `_stage_since` (sim time)
    _stage_since: float = 0.0
    _tip: str | None = None  # the leaf that ran since `_stage_since`

    def on_tick(self, stage: str | None, tip: str | None = None) -> None:
        """The sim time since the last tick went to what ran then; `stage` (its leaf `tip`)
        runs from now."""
        spent = self.sim_time - self._stage_since
        if self._stage is not None:
            self.stage_s[self._stage] = self.stage_s.get(self._stage, 0.0) + spent
        if self._tip is not None:
            self.behaviour_s[self._tip] = self.behaviour_s.get(self._tip, 0.0) + spent
        self._stage, self._stage_since, self._tip = stage, self.sim_time, tip

    @property
    def tracks(self) -> list[PelletRecord]:
        """The pellet records by track id."""
        return [self.pellets[k] for k in sorted(self.pellets)]

    def _get(self, track: Any) -> PelletRecord | None:
        return self.pellets.get(int(track)) if track is not None else None

    def event(self, kind: str, **fields: Any) -> dict[str, Any]:
        """A new event of the run as the controller publishes it, taken in here first.

        It carries the sim time unrounded, and a `place.done` the placed pellet's cycle
        by stage: the events alone rebuild this report (`trees.recorded`).
        """
        event = {"stamp": time.time(), "sim_time": self.sim_time, "kind": kind, **fields}
        if kind == "place.done":
            event["breakdown_s"] = self.cycle_breakdown()
        self.on_event(event)
        return event

    def on_event(self, event: dict[str, Any]) -> None:
        """Update the records from one event."""
        handler = getattr(self, "_on_" + str(event["kind"]).replace(".", "_"), None)
        if handler is not None:
            handler(event)

    def _on_perceived(self, event: dict[str, Any]) -> None:
        for pellet, track in zip(event.get("pellets", []), event.get("tracks", []), strict=False):
            rec = self.pellets.setdefault(
                int(track), PelletRecord(int(track), str(pellet["state"]), list(pellet["position"]))
            )
            if not event.get("kept"):  # a kept look is no new sighting
                rec.seen += 1
            rec.position = list(pellet["position"])
            if rec.lost:  # seen again: back in play
                rec.result, rec.detail, rec.lost = "pending", "", False

    def _on_set_down(self, event: dict[str, Any]) -> None:
        rec = self._get(event.get("track"))
        if rec is not None:
            rec.position = [*event["position"], rec.position[2]]
        self.current, self.held = None, False

    def _on_lost(self, event: dict[str, Any]) -> None:
        rec = self._get(event.get("track"))
        if rec is not None and rec.result == "pending" and rec.id != self.current:
            rec.result, rec.detail = "failed", str(event.get("detail", "lost"))
            rec.lost = True

    def _on_pick_started(self, event: dict[str, Any]) -> None:
        self.current, self.held = int(event["track"]), False
        rec = self._get(self.current)
        if rec is not None:
            rec.attempts += 1
            rec.started_sim = self.sim_time if rec.started_sim is None else rec.started_sim

    def _on_push(self, event: dict[str, Any]) -> None:
        rec = self._get(event.get("track"))
        if rec is not None and event.get("path"):
            rec.pushes += 1
            rec.started_sim = self.sim_time if rec.started_sim is None else rec.started_sim

    def _on_pick_done(self, event: dict[str, Any]) -> None:
        self.held = True

    def _on_changeover(self, event: dict[str, Any]) -> None:
        if (rec := self._get(self.current)) is not None:
            rec.changeover = True

    def cycle_breakdown(self) -> dict[str, float]:
        """The cycle since the last placement by stage, up to now (sim s)."""
        spent = dict(self.stage_s)
        if self._stage is not None:
            spent[self._stage] = spent.get(self._stage, 0.0) + (self.sim_time - self._stage_since)
        return {k: round(spent.get(k, 0.0), 3) for k in STAGES}

    def _on_place_done(self, event: dict[str, Any]) -> None:
        # the controller's event carries the breakdown (the ticks are not on the bus), so
        # a report rebuilt from recorded events has it too
        breakdown = event.get("breakdown_s") or self.cycle_breakdown()
        self.on_tick(self._stage, self._tip)  # up to this moment
        if (rec := self._get(self.current)) is not None:
            rec.result = "placed"
            if rec.started_sim is not None:
                rec.cycle_time_s = round(self.sim_time - rec.started_sim, 3)
            rec.breakdown_s = {k: float(breakdown.get(k, 0.0)) for k in STAGES}
        self.stage_s = {}
        self.current = None

    def _on_retry(self, event: dict[str, Any]) -> None:
        self.retries += 1

    def _on_error(self, event: dict[str, Any]) -> None:
        code = str(event.get("code", "error"))
        self.errors[code] = self.errors.get(code, 0) + 1
        rec = self._get(self.current)
        if rec is not None and code == "not_seated":  # let go, but jammed: out of play
            rec.result, rec.detail = "failed", f"not seated: {event.get('message', '')}"
            self.current, self.held = None, False
        elif rec is not None and code == "jammed":  # taken out of its pipe, still in hand
            rec.detail = f"jammed, taken out: {event.get('message', '')}"
        elif rec is not None and not self.held and code != "estop":
            rec.detail = f"last failed pick: {code}: {event.get('message', '')}"

    def _on_clear(self, event: dict[str, Any]) -> None:
        # the pick area was seen empty: a pellet never acted on and seen in fewer than
        # CONFIRMED looks was a false detection; one seen more often was a pellet, and it
        # left the tray (knocked out by a nudge or a neighbour's pick)
        for rec in self.pellets.values():
            if rec.result not in ("pending", "failed") or rec.attempts or rec.pushes:
                continue
            if rec.seen < CONFIRMED:
                rec.result = "unconfirmed"
            elif rec.result == "pending":
                rec.result = "failed"
                rec.detail = (f"seen in {rec.seen} looks, then not in the pick area when it "
                              "was seen clear: it left the tray")

    def _unconfirm_lost(self) -> None:
        """The run ends (stuck, full, done) without a look that saw the tray clear: a pellet
        lost from view, never acted on and seen in fewer than CONFIRMED looks was a false
        detection too (as `_on_clear` rules), not a pellet that failed."""
        for rec in self.pellets.values():
            if rec.lost and not (rec.attempts or rec.pushes) and rec.seen < CONFIRMED:
                rec.result = "unconfirmed"

    def _on_stuck(self, event: dict[str, Any]) -> None:
        self._unconfirm_lost()
        given_up = {int(t) for t in event.get("given_up", [])}
        why = f": {event['why']}" if event.get("why") else ""
        for rec in self.pellets.values():
            if rec.result == "pending" and rec.id in given_up:
                rec.result, rec.detail = "failed", f"given up after failed picks; {rec.detail}"
            elif rec.result == "pending":
                rec.result = "skipped"
                rec.detail = f"surrounded on all sides (Algorithm 3, case 5){why}"

    def _on_full(self, event: dict[str, Any]) -> None:
        self._unconfirm_lost()
        for rec in self.pellets.values():
            if rec.result == "pending" and rec.id != (self.current if self.held else None):
                rec.result, rec.detail = "skipped", "placement full"

    def _on_done(self, event: dict[str, Any]) -> None:
        self._unconfirm_lost()
        for rec in self.pellets.values():
            if rec.result == "pending":
                rec.result = "failed"
                rec.detail = rec.detail or "not placed when the run ended"

    def on_perception(self, ms: float, worker: str | None = None) -> None:
        """Count one frame's perception time, and the pool's worker that answered it."""
        self.perception_ms.append(ms)
        if worker is not None:
            self.frames_by_worker[worker] = self.frames_by_worker.get(worker, 0) + 1

    def on_motion(self, duration: float, min_duration: float) -> None:
        """Count one finished arm motion: its time and Ruckig's minimum time for it."""
        self.moves += 1
        self.motion_s += duration
        self.min_motion_s += min_duration

    def timing(self) -> dict[str, Any]:
        """Arm motion and perception figures of the run so far."""
        return {
            "moves": self.moves,
            "motion_s": round(self.motion_s, 3),
            "min_motion_s": round(self.min_motion_s, 3),
            "perception_ms": round(float(np.median(self.perception_ms)), 2)
            if self.perception_ms
            else None,
            "frames": len(self.perception_ms),
            "frames_by_worker": dict(self.frames_by_worker),
        }

    def on_state(self, stamp: float) -> None:
        """Follow simulation (robot) time from robot/state."""
        if self.sim_start is None:
            self.sim_start = stamp
        self.sim_time = stamp

    def counts(self) -> dict[str, int]:
        """Pellets by result."""
        tracks = self.confirmed()
        out = {"present": len(tracks), "placed": 0, "failed": 0, "skipped": 0, "pending": 0}
        for t in tracks:
            out[t.result] = out.get(t.result, 0) + 1
        return out

    def metrics(self, wall_s: float) -> dict[str, Any]:
        """The 1 Hz `metrics` payload."""
        c = self.counts()
        placed_times = [t.cycle_time_s for t in self.tracks if t.cycle_time_s is not None]
        return {
            "stamp": time.time(),
            **c,
            "attempts": sum(t.attempts for t in self.tracks),
            "pushes": sum(t.pushes for t in self.tracks),
            "changeovers": sum(t.changeover for t in self.tracks),
            "retries": self.retries,
            "errors": dict(self.errors),
            "sim_time_s": round(self.sim_time - (self.sim_start or self.sim_time), 3),
            "wall_time_s": round(wall_s, 3),
            "cycle_time_s": round(float(np.mean(placed_times)), 3) if placed_times else None,
            **self.timing(),
            "time_by_behaviour_s": self.by_behaviour(),
        }

    def confirmed(self) -> list[PelletRecord]:
        """Tracks that were real pellets: seen in two captures, or acted on."""
        return [
            t for t in self.tracks
            if t.result != "unconfirmed"
            and (t.seen >= 2 or t.attempts or t.pushes or t.result == "placed")
        ]

    def report(self) -> dict[str, Any]:
        """The run report (`--report FILE`); a detection seen once and never again is left out."""
        tracks = self.confirmed()
        c = {"placed": 0, "failed": 0, "skipped": 0, "pending": 0}
        pellets = []
        for t in tracks:
            c[t.result] = c.get(t.result, 0) + 1
            d = asdict(t)
            for key in ("started_sim", "seen", "lost"):
                d.pop(key)
            pellets.append(d)
        return {
            "placement": self.cfg.placement.custom or self.cfg.placement.mode,
            "pellets": pellets,
            "totals": {
                "present": len(tracks),
                "placed": c["placed"],
                "failed": c["failed"] + c["pending"],
                "skipped": c["skipped"],
                "unconfirmed": len(self.tracks) - len(tracks),
                "sim_time_s": round(self.sim_time - (self.sim_start or self.sim_time), 3),
                "wall_time_s": round(time.monotonic() - self.wall_start, 3),
                "retries": self.retries,
                "cycle_breakdown_s": self.mean_breakdown(),
                **self.timing(),
            },
            "time_by_behaviour_s": self.by_behaviour(),
        }

    def by_behaviour(self) -> dict[str, float]:
        """The run's sim time by the leaf behaviour that ran, most first: where a stage's
        time went (from the ticks: the `metrics` carry it to a rebuilt report)."""
        return {k: round(v, 3) for k, v in sorted(self.behaviour_s.items(),
                                                  key=lambda kv: -kv[1])}

    def mean_breakdown(self) -> dict[str, float] | None:
        """The mean cycle of a placed pellet by stage (the parts add up to the mean cycle)."""
        parts = [t.breakdown_s for t in self.tracks if t.breakdown_s is not None]
        if not parts:
            return None
        return {k: round(sum(b[k] for b in parts) / len(parts), 3) for k in STAGES}
