"""The run report from events, and the controller's tracks it never reads."""

from __future__ import annotations

import json
from typing import Any

import pytest

from cell.bus.messages import Pellet
from cell.config import CellConfig
from trees.report import PelletRecord, RunReport
from trees.tracks import Tracks


def det(x: float, y: float, state: str = "sleeping") -> Pellet:
    """A detection as perception/detect gives it."""
    return Pellet(state=state, pixel=[0, 0], position=[x, y, 0.01],  # type: ignore[arg-type]
                  yaw=None if state == "standing" else 0.0)


def event(kind: str, **fields: Any) -> dict[str, Any]:
    """An event as trees/control.py publishes it."""
    return {"stamp": 0.0, "kind": kind, **fields}


class Cell:
    """The controller's side of a run without a tree: its tracks and the events it emits.

    `observe` is what TrackPellets does; `on_event` also updates the tracks the way the
    stages that emit those events do (a failed cycle counts a failed pick, as UntilClear).
    Everything else is the run report's.
    """

    def __init__(self, cfg: CellConfig) -> None:
        self.tracks = Tracks()
        self.run = RunReport(cfg)

    def observe(self, dets: list[Pellet]) -> list[int]:
        ids, lost = self.tracks.observe(dets)
        self.run.on_event(event("perceived", pellets=[d.model_dump(mode="json") for d in dets],
                                tracks=ids))
        for track in lost:
            self.run.on_event(event("lost", track=track, detail="no longer seen in the pick area"))
        return ids

    def on_event(self, e: dict[str, Any]) -> None:
        kind = e["kind"]
        if kind == "pick.started":
            self.tracks.start(e["track"])
        elif kind == "pick.done":
            self.tracks.lifted()
        elif kind == "place.done":
            self.tracks.placed()
        elif kind == "push" and e.get("path"):
            self.tracks.pushed(e.get("track"))
        elif kind == "error" and e.get("code") != "estop":
            self.tracks.pick_failed(dropped=e.get("code") == "dropped")
        self.run.on_event(e)

    @property
    def records(self) -> list[PelletRecord]:
        return self.run.tracks

    def __getattr__(self, name: str) -> Any:
        return getattr(self.run, name)


@pytest.fixture()
def tracker() -> Cell:
    """A cell of the default config."""
    return Cell(CellConfig())


def test_a_pellet_moved_a_centimetre_keeps_its_id(tracker: Cell) -> None:
    assert tracker.observe([det(0.0, 0.0), det(0.05, 0.0, "standing")]) == [0, 1]
    # order of detections does not matter; a 1 cm push is the same pellet
    assert tracker.observe([det(0.05, 0.0, "standing"), det(0.01, 0.0)]) == [1, 0]
    assert tracker.tracks.tracks[0].position == (0.01, 0.0)
    assert [t.initial_state for t in tracker.records] == ["sleeping", "standing"]


def test_a_pushed_pellet_moved_further_is_still_the_same_pellet(tracker: Cell) -> None:
    assert tracker.observe([det(0.0, 0.0), det(0.03, 0.0)]) == [0, 1]
    # the hurdle at 0.03 was pushed 5 cm: beyond the gate, but the only pellet left over
    assert tracker.observe([det(0.0, 0.0), det(0.08, 0.0)]) == [0, 1]
    assert len(tracker.records) == 2 and tracker.run.report()["totals"]["present"] == 2
    # touching neighbours still keep their own ids: the near match comes first
    assert tracker.observe([det(0.012, 0.0), det(0.08, 0.0)]) == [0, 1]


def test_a_pellet_nudged_off_the_wall_is_still_the_same_pellet(tracker: Cell) -> None:
    assert tracker.observe([det(0.0, 0.0), det(0.11, 0.11)]) == [0, 1]
    # a nudge swept the one at the wall 8 cm towards the centre
    assert tracker.observe([det(0.0, 0.0), det(0.055, 0.05)]) == [0, 1]
    assert tracker.run.report()["totals"]["present"] == 2


def test_a_pellet_dropped_on_the_way_is_the_same_pellet_where_it_fell(tracker: Cell) -> None:
    # dense seed 1: lifted at (-0.07, 0.07), it fell from the gripper on the way to the bin
    # and came to rest 10 cm off, counted twice (once failed, once placed)
    assert tracker.observe([det(-0.07, 0.07), det(0.05, -0.02), det(0.08, 0.09)]) == [0, 1, 2]
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("pick.done", track=0))
    tracker.on_event(event("error", stage="StillHeld", code="dropped",
                           message="the pellet left the gripper on the way"))
    # the others where they were, and one pellet more, far from where any was
    assert tracker.observe([det(0.05, -0.02), det(0.08, 0.09), det(-0.06, -0.06)]) == [1, 2, 0]
    assert len(tracker.records) == 3 and tracker.records[0].result == "pending"
    assert tracker.records[0].attempts == 1
    # only the look after the drop reaches that far: a pellet far from every other is new
    assert tracker.observe([det(0.05, -0.02), det(0.08, 0.09), det(-0.06, -0.06),
                            det(0.0, 0.11)]) == [1, 2, 0, 3]


def test_a_lost_pellet_seen_again_is_back_in_play(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05, "slant")])
    tracker.observe([det(0.0, 0.0)])
    tracker.observe([det(0.0, 0.0)])  # missed twice (lost in its cluster): failed
    assert tracker.records[1].result == "failed"
    assert tracker.observe([det(0.0, 0.0), det(0.052, 0.05, "slant")]) == [0, 1]
    assert tracker.records[1].result == "pending" and tracker.records[1].detail == ""
    tracker.on_event(event("pick.started", track=1, state="slant", case=1, pushes=0))
    tracker.on_event(event("pick.done", track=1))
    tracker.on_event(event("place.done", mode="bin"))
    report = tracker.run.report()
    assert report["totals"]["present"] == 2
    assert [p["result"] for p in report["pellets"]] == ["pending", "placed"]
    assert "lost" not in report["pellets"][1]


def test_a_kept_look_is_no_second_sighting(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    ids, _ = tracker.tracks.observe([det(0.0, 0.0), det(0.05, 0.05)], fresh=False)
    tracker.run.on_event(event("perceived", pellets=[det(0.0, 0.0).model_dump(mode="json"),
                                                     det(0.05, 0.05).model_dump(mode="json")],
                               tracks=ids, kept=True))
    assert tracker.run.report()["totals"]["present"] == 0  # each seen in one capture only
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    assert tracker.run.report()["totals"]["present"] == 2


def test_a_new_pellet_gets_a_new_id(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0)])
    assert tracker.observe([det(0.0, 0.0), det(0.08, 0.08)]) == [0, 1]
    assert tracker.observe([det(0.1, -0.1)]) == [2]  # beyond the match gate of every track


def test_a_pellet_unseen_twice_is_failed(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.observe([det(0.0, 0.0)])
    assert tracker.records[1].result == "pending"  # unseen once: maybe hidden
    tracker.observe([det(0.0, 0.0)])
    assert tracker.records[1].result == "failed"
    assert tracker.records[1].detail == "no longer seen in the pick area"
    assert tracker.records[0].result == "pending"


def test_the_pellet_in_the_gripper_is_not_failed_for_being_unseen(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.on_event(event("pick.started", track=1, state="sleeping", case=1, pushes=0))
    tracker.observe([det(0.0, 0.0)])
    tracker.observe([det(0.0, 0.0)])
    assert tracker.records[1].result == "pending"
    tracker.on_event(event("place.done", mode="bin"))
    assert tracker.records[1].result == "placed"


def test_events_drive_the_results_and_cycle_times(tracker: Cell) -> None:
    tracker.on_state(100.0)
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05, "slant"), det(-0.05, 0.05)])
    tracker.on_state(102.0)
    tracker.on_event(event("push", case=2, path=[[0.05, 0.0]], track=1))  # push, look again
    tracker.on_event(event("push", case=2, path=[[0.05, 0.0]], track=1))
    tracker.on_event(event("pick.started", track=1, state="slant", case=2, pushes=1))
    tracker.on_event(event("push", case=2, path=[], track=1))  # a straight descent
    tracker.on_event(event("pick.done", track=1))
    tracker.on_event(event("changeover", upright=True))
    tracker.on_state(109.5)
    tracker.on_event(event("place.done", mode="grid", slot=0))
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("error", stage="Close", code="grasp_failed", message="empty"))
    tracker.on_event(event("retry", attempt=1, of=3, stage="Close", code="grasp_failed"))
    tracker.on_event(event("push", case=1, path=[[0.0, 0.02]], track=0))
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=1))
    tracker.on_state(120.0)
    tracker.on_event(event("stuck", left=2, reasons=["surrounded"]))
    tracker.on_event(event("done", status="SUCCESS"))

    placed, retried, left = tracker.records[1], tracker.records[0], tracker.records[2]
    assert (placed.result, placed.attempts, placed.pushes, placed.changeover) == (
        "placed",
        1,
        2,
        True,
    )
    assert placed.cycle_time_s == pytest.approx(7.5)  # from its first push
    assert tracker.tracks.tracks[1].pushes == 2 and tracker.tracks.get(99) is None
    assert (retried.attempts, retried.pushes, retried.result) == (2, 1, "skipped")
    assert left.result == "skipped" and "case 5" in left.detail
    assert tracker.retries == 1 and tracker.errors == {"grasp_failed": 1}


def test_done_fails_what_is_still_pending(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0)])
    tracker.on_event(event("done", status="FAILURE"))
    assert tracker.records[0].result == "failed"
    assert tracker.records[0].detail == "not placed when the run ended"


def test_failed_picks_count_until_the_pellet_is_held(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("error", stage="DescendPath", code="unreachable", message="no IK"))
    tracker.on_event(event("retry", attempt=1, of=3, stage="DescendPath", code="unreachable"))
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("pick.done", track=0))
    tracker.on_event(event("error", stage="Insert", code="holes_full", message=""))
    assert tracker.tracks.tracks[0].failed_picks == 1  # an error once held is not a failed pick
    assert "unreachable" in tracker.records[0].detail
    tracker.on_event(event("pick.started", track=1, state="sleeping", case=1, pushes=0))
    for _ in range(3):
        tracker.on_event(event("error", stage="Close", code="grasp_failed", message="empty"))
    assert tracker.tracks.tracks[1].failed_picks == 3
    tracker.on_event(event("stuck", left=2, reasons=[], given_up=[1]))
    assert tracker.records[1].result == "failed" and "given up" in tracker.records[1].detail
    assert tracker.records[0].result == "skipped"


def test_motion_and_perception_timing(tracker: Cell) -> None:
    tracker.on_motion(2.0, 1.5)
    tracker.on_motion(1.0, 0.5)
    for ms, worker in ((30.0, "a"), (10.0, None), (20.0, "a")):
        tracker.on_perception(ms, worker)
    t = tracker.timing()
    assert t == {"moves": 2, "motion_s": 3.0, "min_motion_s": 2.0, "perception_ms": 20.0,
                 "frames": 3, "frames_by_worker": {"a": 2}}
    assert tracker.report()["totals"]["min_motion_s"] == 2.0


def test_the_report(tracker: Cell) -> None:
    tracker.on_state(10.0)
    tracker.observe([det(0.0, 0.0, "standing"), det(0.05, 0.05)])
    tracker.observe([det(0.0, 0.0, "standing"), det(0.05, 0.05)])
    tracker.on_event(event("pick.started", track=0, state="standing", case=1, pushes=0))
    tracker.on_state(14.0)
    tracker.on_event(event("place.done", mode="bin"))
    tracker.on_event(event("done", status="FAILURE"))
    report = json.loads(json.dumps(tracker.report()))  # plain JSON

    assert report["placement"] == "bin"
    first = report["pellets"][0]
    assert {
        "id",
        "initial_state",
        "attempts",
        "pushes",
        "changeover",
        "result",
        "cycle_time_s",
    } <= set(first)
    assert "started_sim" not in first and "missing" not in first
    assert (first["id"], first["initial_state"], first["result"]) == (0, "standing", "placed")
    assert first["cycle_time_s"] == pytest.approx(4.0)
    assert report["pellets"][1]["result"] == "failed"
    totals = report["totals"]
    assert {k: totals[k] for k in ("present", "placed", "failed", "skipped")} == {
        "present": 2,
        "placed": 1,
        "failed": 1,
        "skipped": 0,
    }
    assert totals["sim_time_s"] == pytest.approx(4.0)
    assert totals["wall_time_s"] >= 0.0


def test_the_report_names_a_custom_placement() -> None:
    cfg = CellConfig.model_validate({"placement": {"custom": "mypkg.mymodule:create"}})
    assert RunReport(cfg).report()["placement"] == "mypkg.mymodule:create"


def test_the_metrics(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.on_event(event("push", case=1, path=[[0.0, 0.02]], track=0))
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=1))
    tracker.on_event(event("changeover", upright=True))
    tracker.on_event(event("place.done", mode="bin"))
    m = json.loads(json.dumps(tracker.metrics(wall_s=3.21)))
    assert {
        "stamp",
        "present",
        "placed",
        "failed",
        "skipped",
        "pending",
        "attempts",
        "pushes",
        "changeovers",
        "retries",
        "errors",
        "sim_time_s",
        "wall_time_s",
        "cycle_time_s",
        "perception_ms",
    } <= set(m)
    counts = ("present", "placed", "pending", "attempts", "pushes", "changeovers")
    assert [m[k] for k in counts] == [2, 1, 1, 1, 1, 1]
    assert m["wall_time_s"] == 3.21


def test_a_detection_seen_once_is_left_out_of_the_report(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.observe([det(0.0, 0.0)])
    tracker.observe([det(0.0, 0.0)])
    report = tracker.report()
    assert [p["id"] for p in report["pellets"]] == [0]
    assert report["totals"]["present"] == 1 and report["totals"]["unconfirmed"] == 1


def _clear_after(tracker: Cell, looks: int) -> dict[str, Any]:
    """Two pellets seen in `looks` looks, the first placed, then the area seen clear."""
    for _ in range(looks):
        tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("place.done", mode="bin"))
    tracker.observe([])
    tracker.on_event(event("clear"))
    return tracker.report()


def test_tracks_never_acted_on_are_dropped_when_the_area_is_seen_clear(tracker: Cell) -> None:
    report = _clear_after(tracker, 2)
    assert [(p["id"], p["result"]) for p in report["pellets"]] == [(0, "placed")]
    assert report["totals"]["failed"] == 0 and report["totals"]["unconfirmed"] == 1


@pytest.mark.parametrize("end", ["stuck", "done"])
def test_a_false_detection_lost_before_a_stuck_or_done_end_is_unconfirmed(
    tracker: Cell, end: str
) -> None:
    """Dense seed 0 ended stuck: a detection seen in 2 looks and then not again had been
    counted a failed pellet (the tray was never seen clear, where the rule was applied)."""
    for _ in range(2):
        tracker.observe([det(0.0, 0.0), det(0.05, 0.05), det(-0.05, -0.05)])
    for _ in range(3):
        tracker.observe([det(0.0, 0.0), det(-0.05, -0.05)])  # the one at 0.05 is lost
    tracker.on_event(event(end, left=2, given_up=[], why="", status="SUCCESS"))
    report = tracker.run.report()
    assert [p["id"] for p in report["pellets"]] == [0, 2]
    assert report["totals"]["unconfirmed"] == 1 and report["totals"]["failed"] == (
        2 if end == "done" else 0)


def test_a_pellet_seen_in_many_looks_that_left_the_tray_unacted_is_failed(tracker: Cell) -> None:
    """A soak's standing pellet, nudged off the tray's rim onto the table, was seen in 15
    looks and never picked: it was a pellet, lost, not a false detection."""
    report = _clear_after(tracker, 3)
    assert [(p["id"], p["result"]) for p in report["pellets"]] == [(0, "placed"), (1, "failed")]
    assert "left the tray" in report["pellets"][1]["detail"]
    assert report["totals"]["present"] == 2 and report["totals"]["unconfirmed"] == 0


def test_a_placed_pellets_cycle_is_split_by_stage(tracker: Cell) -> None:
    run = tracker.run
    tracker.on_state(10.0)
    run.on_tick("view_move")
    tracker.on_state(12.0)
    run.on_tick("perception")
    tracker.observe([det(0.0, 0.0)])
    tracker.on_state(12.5)
    run.on_tick("pick")
    tracker.on_event(event("pick.started", track=0, state="sleeping", case="1", pushes=0))
    tracker.on_state(15.0)
    run.on_tick("place")
    tracker.on_state(16.0)
    tracker.on_event(event("place.done", mode="bin"))
    (placed,) = run.report()["pellets"]
    assert placed["breakdown_s"]["view_move"] == pytest.approx(2.0)
    assert placed["breakdown_s"]["perception"] == pytest.approx(0.5)
    assert placed["breakdown_s"]["pick"] == pytest.approx(2.5)
    assert placed["breakdown_s"]["place"] == pytest.approx(1.0)
    assert sum(placed["breakdown_s"].values()) == pytest.approx(16.0 - 10.0)  # adds up
    assert run.report()["totals"]["cycle_breakdown_s"] == placed["breakdown_s"]


def test_the_run_time_is_split_by_the_behaviour_that_ran(tracker: Cell) -> None:
    run = tracker.run
    tracker.on_state(10.0)
    run.on_tick("view_move", "ToPickView")
    tracker.on_state(12.0)
    run.on_tick("place", "Up")
    tracker.on_state(12.5)
    run.on_tick("place", "IntoPocket")
    tracker.on_state(13.0)
    run.on_tick("place", "Up")
    tracker.on_state(14.5)
    run.on_tick(None)
    by_behaviour = run.report()["time_by_behaviour_s"]
    assert by_behaviour == {"Up": pytest.approx(2.0), "ToPickView": pytest.approx(2.0),
                            "IntoPocket": pytest.approx(0.5)}
    assert list(by_behaviour)[:2] in (["Up", "ToPickView"], ["ToPickView", "Up"])  # most first


def test_every_behaviour_of_the_cycle_has_its_stage() -> None:
    from trees.factory import create_root
    from trees.report import STAGES, stage_of

    root = create_root(CellConfig.model_validate({"placement": {"mode": "hole"}}))
    nodes = {n.name: n for n in root.iterate()}
    expected = {"ToPickView": "view_move", "Capture": "capture", "Detect": "perception",
                "TrackPellets": "planning", "PushHurdlesPath": "push", "DescendPath": "pick",
                "Close": "gripper", "DetectPedestal": "changeover", "CaptureHoles": "place",
                "Insert": "place", "Release": "gripper", "Verify": "place",
                "ClearOrStuck": "waiting", "Calibrate": None, "Home": None}
    assert {name: stage_of(nodes[name]) for name in expected} == expected
    in_loop = [n for n in root.iterate() if stage_of(n) is not None]
    assert {stage_of(n) for n in in_loop} <= set(STAGES)


def test_a_full_placement_skips_the_pellets_left(tracker: Cell) -> None:
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.observe([det(0.0, 0.0), det(0.05, 0.05)])
    tracker.on_event(event("pick.started", track=0, state="sleeping", case=1, pushes=0))
    tracker.on_event(event("pick.done", track=0))
    tracker.on_event(event("place.done", mode="hole"))
    tracker.on_event(event("full", detail="placement full"))
    tracker.on_event(event("done", status="SUCCESS"))
    totals = tracker.run.report()["totals"]
    assert (totals["present"], totals["placed"], totals["skipped"], totals["failed"]) == (
        2, 1, 1, 0)
    assert tracker.records[1].detail == "placement full"
