"""What the controller knows of the run: pellet tracks, counts, timings, the JSON report."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from cell.config import CellConfig

MATCH_GATE_M = 0.03  # a pellet seen again within this of where it was is the same pellet


@dataclass
class Track:
    """One pellet as the controller follows it from capture to capture."""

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
    missing: int = 0
    seen: int = 1
    detail: str = ""
    failed_picks: int = 0  # picks of this pellet that failed before it was held


@dataclass
class Tracker:
    """Follows pellets across captures and turns events into the report and metrics."""

    cfg: CellConfig
    tracks: list[Track] = field(default_factory=list)
    current: int | None = None
    sim_time: float = 0.0
    sim_start: float | None = None
    wall_start: float = field(default_factory=time.monotonic)
    perception_ms: list[float] = field(default_factory=list)
    motion_s: float = 0.0
    min_motion_s: float = 0.0
    moves: int = 0
    retries: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    held: bool = False  # the current pellet is in the gripper (pick.done seen)

    def observe(self, detections: list[dict[str, Any]]) -> list[int]:
        """Match a capture's detections to the live tracks; new pellets get new tracks."""
        live = [t for t in self.tracks if t.result == "pending"]
        ids = [-1] * len(detections)
        if live and detections:
            D = np.array(
                [
                    [
                        math.hypot(
                            d["position"][0] - t.position[0], d["position"][1] - t.position[1]
                        )
                        for t in live
                    ]
                    for d in detections
                ]
            )
            rows, cols = linear_sum_assignment(D)
            for r, c in zip(rows, cols, strict=True):
                if D[r, c] <= MATCH_GATE_M:
                    ids[r] = live[c].id
                    live[c].position = list(detections[r]["position"])
                    live[c].missing = 0
                    live[c].seen += 1
        seen = set(ids)
        for t in live:
            if t.id not in seen:
                t.missing += 1
                if t.missing >= 2 and t.id != self.current:
                    t.result, t.detail = "failed", "no longer seen in the pick area"
        for k, d in enumerate(detections):
            if ids[k] < 0:
                t = Track(len(self.tracks), str(d["state"]), list(d["position"]))
                self.tracks.append(t)
                ids[k] = t.id
        return ids

    def pushes_of(self, track: int) -> int:
        """How many times hurdles were pushed away from this pellet."""
        return self.tracks[track].pushes if 0 <= track < len(self.tracks) else 0

    def on_event(self, event: dict[str, Any]) -> None:
        """Update the tracks from one event."""
        kind = event["kind"]
        t = (
            self.tracks[self.current]
            if self.current is not None and self.current < len(self.tracks)
            else None
        )
        if kind == "pick.started":
            self.current = int(event["track"])
            self.held = False
            t = self.tracks[self.current]
            t.attempts += 1
            if t.started_sim is None:
                t.started_sim = self.sim_time
        elif kind == "push" and event.get("track") is not None and event.get("path"):
            track = int(event["track"])
            if 0 <= track < len(self.tracks):
                self.tracks[track].pushes += 1
                if self.tracks[track].started_sim is None:
                    self.tracks[track].started_sim = self.sim_time
        elif kind == "pick.done":
            self.held = True
        elif kind == "changeover" and t is not None:
            t.changeover = True
        elif kind == "place.done" and t is not None:
            t.result = "placed"
            if t.started_sim is not None:
                t.cycle_time_s = round(self.sim_time - t.started_sim, 3)
            self.current = None
        elif kind == "retry":
            self.retries += 1
        elif kind == "error":
            code = str(event.get("code", "error"))
            self.errors[code] = self.errors.get(code, 0) + 1
            if t is not None and not self.held and code != "estop":
                t.failed_picks += 1
                t.detail = f"last failed pick: {code}: {event.get('message', '')}"
        elif kind == "clear":
            # the pick area was seen empty: a track never acted on and no longer seen was a
            # false detection (a pellet knocked out of the tray is the bench's to find)
            for tr in self.tracks:
                if tr.result in ("pending", "failed") and not tr.attempts and not tr.pushes:
                    tr.result = "unconfirmed"
        elif kind == "stuck":
            for tr in self.tracks:
                if tr.result == "pending" and tr.failed_picks >= self.cfg.tree.retries:
                    tr.result = "failed"
                    tr.detail = f"given up after {tr.failed_picks} failed picks; {tr.detail}"
                elif tr.result == "pending":
                    tr.result, tr.detail = (
                        "skipped",
                        "surrounded on all sides (Algorithm 3, case 5)",
                    )
        elif kind == "done":
            for tr in self.tracks:
                if tr.result == "pending":
                    tr.result = "failed"
                    tr.detail = tr.detail or "not placed when the run ended"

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
        }

    def confirmed(self) -> list[Track]:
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
            for key in ("started_sim", "missing", "seen", "failed_picks"):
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
                **self.timing(),
            },
        }
