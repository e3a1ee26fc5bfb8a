"""`cell run` end to end: the cell clears a seeded scene into its placement (checked on truth)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.e2e.conftest import ROOT, cell_run_args, free_port

pytestmark = pytest.mark.e2e

SEED = 3
PELLETS = 8
RUN_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def calibration(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One calibration file shared by the runs of this module (the first run makes it)."""
    return tmp_path_factory.mktemp("cal") / "calibration.json"


def run_cell(
    tmp: Path, calibration: Path, mode: str, *sets: str
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run `cell run` on the seeded scene; return the report and the final sim/truth."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = cell_run_args(tmp, endpoint, calibration, f"placement.mode={mode}",
                         f"sim.pellets={PELLETS}", f"sim.seed={SEED}", *sets)
    proc = subprocess.run(args, cwd=tmp, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    control = tmp / "logs" / "control.log"
    tail = control.read_text()[-4000:] if control.exists() else proc.stderr[-4000:]
    assert proc.returncode == 0, f"cell run failed ({proc.returncode}):\n{tail}"
    report = json.loads((tmp / "report.json").read_text())
    return report, json.loads((tmp / "truth.json").read_text())


def check_report(report: dict[str, Any], mode: str, placed: int) -> None:
    assert report["placement"] == mode
    totals = report["totals"]
    for key in ("present", "placed", "failed", "skipped", "sim_time_s", "wall_time_s"):
        assert key in totals
    assert totals["placed"] == placed
    for pellet in report["pellets"]:
        for key in ("id", "initial_state", "attempts", "pushes", "changeover", "result",
                    "cycle_time_s"):
            assert key in pellet
        assert pellet["result"] in ("placed", "failed", "skipped")
    assert sum(p["result"] == "placed" for p in report["pellets"]) == placed


def check_events(tmp: Path, report: dict[str, Any]) -> list[dict[str, Any]]:
    """The run's events (logs/events.jsonl): every pick's pushes are the hurdles it pushed."""
    events = [json.loads(line) for line in (tmp / "logs" / "events.jsonl").read_text().splitlines()]
    assert events[-1]["kind"] == "done"
    starts = [i for i, e in enumerate(events) if e["kind"] == "pick.started"]
    assert len(starts) == sum(p["attempts"] for p in report["pellets"])
    for i in starts:
        started = events[i]
        # the pick's own sweep follows: it pushes what the plan said it would
        push = next(e for e in events[i + 1:] if e["kind"] == "push")
        assert push["track"] == started["track"]
        assert started["pushes"] == len(started["hurdles"]) == len(push["hurdles"])
        assert push["hurdles"] == started["hurdles"] == started["plan"]["hurdles"]
        assert bool(push["path"]) == bool(started["plan"]["path"])
    # a doubtful target (the views did not agree on it) is picked only on the last side look
    # of a cycle (the second side view's, tree.side_looks 2)
    view = None
    for e in events:
        if e["kind"] == "perceived":
            view = e["view"]
            assert not (view != "pick_area" and e["kept"])  # a side look is a new one
        elif e["kind"] == "pick.started":
            assert view == "pick_area_side_y" or not e["plan"]["doubtful"], e["reason"]
    return [events[i] for i in starts]


def test_bin(tmp_path: Path, calibration: Path) -> None:
    report, truth = run_cell(tmp_path, calibration, "bin")
    locations = [p["location"] for p in truth["pellets"]]
    assert len(locations) == PELLETS
    assert locations == ["bin"] * PELLETS, locations
    check_report(report, "bin", PELLETS)
    picks = check_events(tmp_path, report)
    # the seeded scene has touching pellets: some pick comes down at a free section and
    # sweeps its path to the grasp (Algorithm 3's cases 2-4). None needs to push a hurdle
    # aside any more (a slant pellet is gripped straight down, and pushes rank last); that
    # a path's hurdles are the ones it pushes, `check_events` checks wherever they occur
    assert any(e["plan"]["path"] and e["case"] != "1" for e in picks)
    # the bin takes any grasp: lying pellets are dropped as picked, no change-over
    assert any(p["initial_state"] != "standing" for p in report["pellets"])
    assert not any(p["changeover"] for p in report["pellets"])


def test_grid(tmp_path: Path, calibration: Path) -> None:
    report, truth = run_cell(tmp_path, calibration, "grid")
    pellets = truth["pellets"]
    assert [p["location"] for p in pellets] == ["grid"] * PELLETS, pellets
    assert all(p["state"] == "standing" for p in pellets), [p["state"] for p in pellets]
    slots = [p["slot"] for p in pellets]
    assert len(set(slots)) == PELLETS, slots
    check_report(report, "grid", PELLETS)


def test_a_full_plate_is_a_normal_end(tmp_path: Path, calibration: Path) -> None:
    # 6 pellets, a plate of 4 pipes: 4 inserted, 2 left where they lie, nothing failed
    args = ["placement.mode=hole", "layout.hole_count=4", "sim.pellets=6", f"sim.seed={SEED}"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.run(cell_run_args(tmp_path, endpoint, calibration, *args), cwd=tmp_path,
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((tmp_path / "report.json").read_text())
    truth = json.loads((tmp_path / "truth.json").read_text())
    locations = sorted(p["location"] for p in truth["pellets"])
    assert locations == ["hole"] * 4 + ["pick_area"] * 2, locations
    totals = report["totals"]
    assert (totals["placed"], totals["failed"], totals["skipped"]) == (4, 0, 2), totals
    assert [p["detail"] for p in report["pellets"] if p["result"] == "skipped"] == [
        "placement full"] * 2


def test_hole(tmp_path: Path, calibration: Path) -> None:
    # a plate of 8 pipes (two rows) for the 8 pellets
    report, truth = run_cell(tmp_path, calibration, "hole", "layout.hole_count=8",
                             "layout.hole_pitch=0.05")
    pellets = truth["pellets"]
    assert [p["location"] for p in pellets] == ["hole"] * PELLETS, pellets
    slots = [p["slot"] for p in pellets]
    assert len(set(slots)) == PELLETS, slots
    check_report(report, "hole", PELLETS)


def test_a_cell_on_mutual_tls_clears_its_scene(tmp_path: Path, calibration: Path) -> None:
    """`bus.tls_dir`: every peer on TLS with its role's certificate and the access rules."""
    from cell.bus.certs import make_certs

    make_certs(tmp_path / "certs")
    report, truth = run_cell(tmp_path, calibration, "bin", "sim.pellets=4",
                             f"bus.tls_dir={json.dumps(str(tmp_path / 'certs'))}")
    assert [p["location"] for p in truth["pellets"]] == ["bin"] * 4
    check_report(report, "bin", 4)


def test_a_pellet_along_the_rim_is_gripped_by_its_ends_set_aside_and_inserted(
    tmp_path: Path, calibration: Path
) -> None:
    """A sleeping pellet lying along the rim has no room for a finger at its long side: it
    is gripped by its end faces, set aside in the open (no change-over stands it up held
    so), picked again across its diameter and inserted; a free one beside it too."""
    import math

    from scipy.spatial.transform import Rotation

    from cell.bus.client import request_json
    from cell.config import CellConfig
    from tests.e2e.conftest import run_control, start_cell, start_peer, stop_cell

    cfg = CellConfig()
    d, length = cfg.pellet.diameter, cfg.pellet.length
    along_x = Rotation.from_euler("xyz", [math.pi / 2, 0.0, math.pi / 2]).as_quat().tolist()
    rim_y = cfg.layout.pick_area_size / 2 - d / 2 - 0.003  # its side 3 mm from the rim
    world = {
        "seed": 0, "sim_time": 0.0,
        "pellets": [
            {"position": [-0.03, rim_y, d / 2], "quat": along_x, "diameter": d, "length": length},
            {"position": [0.04, -0.03, length / 2], "quat": [0.0, 0.0, 0.0, 1.0],
             "diameter": d, "length": length},
        ],
        "robot": {"q": list(cfg.robot.home),
                  "gripper": {"fingers": [0.004, 0.004], "command": "open", "force": 30.0,
                              "open_width": 0.008}},
    }
    (tmp_path / "world.json").write_text(json.dumps(world))
    cell = start_cell(tmp_path, "sim", f"sim.state_path={json.dumps(str(tmp_path / 'world.json'))}",
                      "placement.mode=hole", "layout.hole_count=4",
                      cell_id=f"endgrip-{os.getpid()}")
    try:
        cal = json.dumps(str(calibration))
        start_peer(cell, tmp_path, "perception", "--set", f"perception.calibration_path={cal}")
        events = run_control(cell, tmp_path, calibration, "placement.mode=hole",
                             "layout.hole_count=4", timeout=RUN_TIMEOUT_S)
        truth = request_json(cell.session, cell.key("sim/truth"), {}, timeout=60)
        assert [q["location"] for q in truth["pellets"]] == ["hole", "hole"], truth["pellets"]
        starts = [i for i, e in enumerate(events) if e["kind"] == "pick.started"]
        ends = [i for i in starts if events[i]["plan"]["end_grip"]]
        assert len(ends) == 1, [events[i]["reason"] for i in starts]
        track = events[ends[0]]["track"]
        after = [e for e in events[ends[0] + 1:]
                 if e.get("track") == track and e["kind"] != "push"]
        # lifted by its ends, set down in the open under its track, then picked across
        assert [e["kind"] for e in after[:3]] == ["pick.done", "set_down", "pick.started"], after
        assert not after[2]["plan"]["end_grip"]
        assert not any(e["kind"] == "changeover" for e in events[ends[0]:events.index(after[1])])
        report = json.loads((tmp_path / "report.json").read_text())
        assert report["totals"]["placed"] == 2, report["totals"]
    finally:
        stop_cell(cell)
