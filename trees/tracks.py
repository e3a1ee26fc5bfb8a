"""The controller's memory of the pellets: which detection is which pellet, across looks.

The planner needs it: a pellet whose pick failed goes after the others and is given up
after `tree.retries` failed picks, and a pellet whose hurdles were pushed gets its
fresh look only so many times. A pellet given up where it lay is not given up where a
push or a nudge has since moved it (`READMIT_MOVED_M`, or seen in another state): it gets
one pick more there, `READMITS` times at most (dense seed 3: a pellet leaning on
another failed three times, was stirred to the tray centre and stood up there, alone,
and the run ended stuck on it after four nudges).

Each look's detections are matched to the tracks that are still in play (Hungarian
assignment on the table-plane distance, gated at `TRACK_GATE_M`: a pellet seen again
within that of where it was is the same pellet; a larger gate would swap neighbours that
touch; a standing pellet seen lying, or a lying one standing, counts `STATE_CHANGE_M`
farther off). Then a track and a detection that are both left over, within
`TRACK_REGATE_M`, are one pellet that moved further (a pushed hurdle, a pellet nudged off
the wall): pellets do not appear from nowhere, and counting it twice, once lost and once
new, is the miscount to avoid. A track missed by two new looks in a row, and not the one
in the gripper, has left the pick area (knocked out) or is no longer seen (a slant pellet
lost in its cluster); seen again near where it was last, it is that pellet back in play,
not a new one. A pellet that fell from the gripper on the way (`dropped`) lands anywhere:
the next look gives it the nearest detection the others left over, at any distance in the
tray (dense seed 1: one fell 10 cm from where it was picked and was counted twice, once
failed and once placed). So may a neighbour that came up with the lifted pellet unseen
(`TRACK_LIFTED_WITH_M`; quick hole seed 2: one lifted with a slant pellet fell back 12 cm
away).

A pellet in a cluster is confirmed when two views agree on it: the latest look and the
latest from another view (the pick view, the side views `camera.side_view_offset` along
+x and along +y) found it in the same state, within `CONFIRM_GATE_M` and
`CONFIRM_AXIS_DEG` of each other. The cluster search's mistakes in a dense tray depend on
the view: on 20 dense frames, a second view 3 cm to the side disagreed with 76 % of the
clustered detections that were wrong (a wrong state, the place 4 mm or the axis 10° off)
and with 5 % of the right ones. Until it is confirmed, it is doubtful (`doubtful`), and
the planner picks it after the others. Where the pick view and the first side view
disagree, the second side view decides: of the 56 detections the side view doubted on
those frames, the second side view saw 38 as one of the two views did, and 28 of those
were right (74 %); the side view's own detections of the 56, which the pick took before,
were right for 10 (18 %).

This is controller state (it lives on the blackboard); the run report does not read it,
it follows the events the stages emit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cell.bus.messages import Pellet
from cell.geometry import axis_diff_deg, match_gated

TRACK_GATE_M = 0.03
# a track and a detection both left over, this near, are a pellet the cell moved: a nudge
# sweeps one from 4 cm behind it to 3 cm past, a pushed hurdle goes a pellet length
TRACK_REGATE_M = 0.10
MISSES_TO_LOSE = 2
# a standing pellet seen lying, or a lying one standing, is this much farther off: a push
# topples one now and then, but a track taking a neighbour of the other state is the
# commoner mistake (the looks of 24 recorded dense runs tracked again,
# tests/trees/track_replay.py: tracks that swapped pellets 210 -> 173, tracks lost for a
# pellet picked under another 28 -> 22)
STATE_CHANGE_M = 0.02
TRACK_DROPPED_GATE_M = 0.4  # m: a dropped pellet is anywhere in the tray (its diagonal)
# a neighbour this near a lifted pellet may have come up with it and fallen anywhere
TRACK_LIFTED_WITH_M = 0.04
# two views agree on a pellet: the same state, this near, the axes this close
READMIT_MOVED_M = 0.01  # m from where its last pick failed: a given-up pellet is in play again
READMITS = 2  # times a track may be given up and taken back so
CONFIRM_GATE_M = 0.005
CONFIRM_AXIS_DEG = 10.0
# the looks a track remembers a sighting from: the pick view, the side views along +x, +y
PICK_VIEW, SIDE_VIEW, SIDE_VIEW_Y = 0, 1, 2
VIEW_NAMES = ("pick_area", "pick_area_side", "pick_area_side_y")  # their board.VIEW, by view
SIDE_AXES = {SIDE_VIEW: (1.0, 0.0), SIDE_VIEW_Y: (0.0, 1.0)}  # × camera.side_view_offset


def view_index(name: str) -> int:
    """The view of a capture's board.VIEW name (anything else: the pick view)."""
    return VIEW_NAMES.index(name) if name in VIEW_NAMES else PICK_VIEW


class _Seen(Protocol):
    """A detection as a look reports it: a bus `Pellet`, or perception's `Detection`."""

    @property
    def state(self) -> str: ...
    @property
    def position(self) -> Sequence[float]: ...
    @property
    def yaw(self) -> float | None: ...


@dataclass(frozen=True)
class Sighting:
    """What one look saw of a pellet."""

    state: str
    xy: tuple[float, float]
    yaw: float | None

    @classmethod
    def of(cls, p: _Seen) -> Sighting:
        """The sighting of a detection."""
        return cls(p.state, (p.position[0], p.position[1]), p.yaw)

    def agrees(self, other: Sighting) -> bool:
        """Whether two looks saw the same pellet alike (state, place, axis)."""
        if self.state != other.state or math.dist(self.xy, other.xy) > CONFIRM_GATE_M:
            return False
        if self.yaw is None or other.yaw is None:
            return self.yaw is None and other.yaw is None
        return axis_diff_deg(self.yaw, other.yaw) <= CONFIRM_AXIS_DEG


@dataclass
class Track:
    """One pellet as the controller follows it from look to look."""

    id: int
    position: tuple[float, float]
    failed_picks: int = 0
    pushes: int = 0  # sweeps that pushed its hurdles aside
    missing: int = 0  # looks in a row that did not see it
    in_play: bool = True  # False once placed or lost
    lost: bool = False  # left play unseen (it may be seen again)
    seen: dict[int, Sighting] = field(default_factory=dict)  # the latest sighting per view
    state: str | None = None  # as the latest fresh look saw it
    confirmed: bool = False  # the latest look agreed with the latest from the other view
    failed_at: tuple[tuple[float, float], str | None] | None = None  # place, state: last failure
    readmits: int = 0  # times it was given up and taken back (`Tracks.readmit`)


def _upright(state: str | None) -> bool | None:
    return None if state is None else state == "standing"


def _claim(ids: list[int], xy: Sequence[tuple[float, float]], states: Sequence[str],
           tracks: Sequence[Track], gate: float) -> list[Track]:
    """Give the detections still without a track (id -1) the nearest of `tracks` within
    `gate` (a standing pellet seen lying, or a lying one standing, `STATE_CHANGE_M`
    farther); those tracks move there. Returns the tracks claimed."""
    left = [i for i in range(len(xy)) if ids[i] < 0]
    if not left or not tracks:
        return []
    was = [_upright(t.state) for t in tracks]
    extra = [[STATE_CHANGE_M if w is not None and w != (states[i] == "standing") else 0.0
              for w in was] for i in left]
    claimed = []
    for a, b in match_gated([xy[i] for i in left], [t.position for t in tracks], gate,
                            np.array(extra)):
        t = tracks[b]
        ids[left[a]] = t.id
        t.position, t.missing = xy[left[a]], 0
        claimed.append(t)
    return claimed


@dataclass
class Tracks:
    """Every track of the run; `current` is the one being picked."""

    tracks: list[Track] = field(default_factory=list)
    current: int | None = None
    held: bool = False  # the current pellet was lifted (a later failure is no failed pick)
    last_placed: int | None = None  # the pellet let go last over its pipe or pocket
    dropped: int | None = None  # fell from the gripper on the way: on the table, somewhere
    lifted_at: tuple[float, float] | None = None  # where the last pellet lifted lay

    def observe(
        self, pellets: Sequence[Pellet], fresh: bool = True, view: int = PICK_VIEW
    ) -> tuple[list[int], list[int]]:
        """Track ids of a look's pellets (new pellets get new tracks), and the tracks lost.

        A lost track seen again (within `TRACK_GATE_M` of where it was last) is back in
        play under its id.

        A look kept from an earlier cycle (`fresh` False) is no new sighting: it counts no
        track missing again and confirms none. A fresh look from `view` confirms the
        tracks it saw as the other view's latest look did.
        """
        live = [t for t in self.tracks if t.in_play]
        xy = [(p.position[0], p.position[1]) for p in pellets]
        states = [p.state for p in pellets]
        ids = [-1] * len(pellets)
        _claim(ids, xy, states, live, TRACK_GATE_M)
        in_hand = self.current if self.held else None  # it is not on the table
        matched = set(ids)
        _claim(ids, xy, states, [t for t in live if t.id not in matched and t.id != in_hand],
               TRACK_REGATE_M)
        matched = set(ids)
        _claim(ids, xy, states,
               [t for t in live if t.id not in matched and (t.id == self.dropped or (
                   self.lifted_at is not None and t.id != in_hand
                   and math.dist(t.position, self.lifted_at) < TRACK_LIFTED_WITH_M))],
               TRACK_DROPPED_GATE_M)
        if fresh:
            self.dropped = self.lifted_at = None
        for t in _claim(ids, xy, states, [t for t in self.tracks if t.lost], TRACK_GATE_M):
            t.in_play, t.lost = True, False
        seen = set(ids)
        lost = []
        for t in live:
            if t.id in seen or not fresh:
                continue
            t.missing += 1
            if t.missing >= MISSES_TO_LOSE and t.id != self.current:
                t.in_play, t.lost = False, True
                lost.append(t.id)
        for i, p in enumerate(xy):
            if ids[i] < 0:
                self.tracks.append(Track(len(self.tracks), p))
                ids[i] = len(self.tracks) - 1
        if fresh:
            for tid, pellet in zip(ids, pellets, strict=True):
                t, now = self.tracks[tid], Sighting.of(pellet)
                t.confirmed = any(now.agrees(s) for v, s in t.seen.items() if v != view)
                t.seen[view] = now
                t.state = pellet.state
        return ids, lost

    def doubtful(self, ids: Sequence[int], pellets: Sequence[Pellet]) -> set[int]:
        """Indices of a look's pellets to pick after the others: not confirmed, and in a
        cluster or never seen from the pick view."""
        out = set()
        for i, (tid, p) in enumerate(zip(ids, pellets, strict=True)):
            t = self.get(tid)
            if t is not None and not t.confirmed and (p.in_cluster or PICK_VIEW not in t.seen):
                out.add(i)
        return out

    def get(self, track: int | None) -> Track | None:
        """A track by id (None for a nudge or an unknown id)."""
        return self.tracks[track] if track is not None and 0 <= track < len(self.tracks) else None

    def failed_picks(self, ids: Sequence[int]) -> dict[int, int]:
        """Failed picks per detection index of a look."""
        return {i: t.failed_picks for i, tid in enumerate(ids) if (t := self.get(tid))}

    def given_up(self, ids: Sequence[int], retries: int) -> list[int]:
        """Detection indices of a look whose pellet's picks failed `retries` times: given
        up (it still occupies its place)."""
        return [i for i, n in self.failed_picks(ids).items() if n >= retries]

    def readmit(self, ids: Sequence[int], retries: int) -> list[int]:
        """Tracks of a look given up (`retries` failed picks) whose pellet is no longer as
        its last pick failed on it: `READMIT_MOVED_M` from there, or seen in another state.
        Each gets one pick more, `READMITS` times at most. Returns their ids."""
        out = []
        for i in self.given_up(ids, retries) if retries >= 1 else []:
            t = self.tracks[ids[i]]
            if t.failed_at is None or t.readmits >= READMITS:
                continue
            where, state = t.failed_at
            if math.dist(t.position, where) >= READMIT_MOVED_M or (
                    None not in (state, t.state) and state != t.state):
                t.failed_picks, t.readmits = retries - 1, t.readmits + 1
                out.append(t.id)
        return out

    def start(self, track: int | None) -> None:
        """A pick of this track begins."""
        self.current, self.held = track, False

    def lifted(self) -> None:
        """The current pellet is in the gripper (a neighbour may have come up with it)."""
        self.held = True
        if t := self.get(self.current):
            self.lifted_at = t.position

    def pushed(self, track: int | None) -> None:
        """Hurdles of this track were pushed aside."""
        if t := self.get(track):
            t.pushes += 1

    def pick_failed(self, dropped: bool = False) -> None:
        """A cycle failed: a failed pick of the current pellet unless it was lifted;
        `dropped`, it was lifted and fell on the way (it is on the table again)."""
        t = self.get(self.current)
        if not self.held and t is not None:
            t.failed_picks += 1
            t.failed_at = (t.position, t.state)
        elif dropped and t is not None:
            self.dropped, self.held = t.id, False

    def set_down(self, xy: tuple[float, float]) -> None:
        """The pellet in hand was set down at `xy` in the pick area: in play there again."""
        if self.held and (t := self.get(self.current)):
            t.position, t.in_play, t.lost, t.missing = xy, True, False, 0
            t.seen, t.confirmed, t.state = {}, False, None  # it lies somewhere new
        self.current, self.held = None, False

    def placed(self) -> None:
        """The current pellet was placed: it leaves play."""
        if t := self.get(self.current):
            t.in_play = False
        self.current, self.last_placed = None, self.current

    def back_in_hand(self) -> None:
        """The pellet let go last never left the fingers: it is the current one, held."""
        if t := self.get(self.last_placed):
            t.in_play = True
            self.current, self.held, self.last_placed = t.id, True, None
