"""`cell bench` end to end on a tiny preset: two scenes (bin, hole), real processes, real sim."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.e2e.conftest import ROOT

pytestmark = pytest.mark.e2e

KEYS = {
    "pick_efficiency", "clearance", "hole_insertion_efficiency", "orientation_error_deg",
    "position_error_mm", "classification_accuracy", "cycle_time_s", "picks_per_hour",
    "motion_share", "limit_ratio", "perception_ms", "failures", "baselines", "pellets", "seed",
}


def tiny_bench(tmp: Path, seed: int) -> dict[str, Any]:
    """Run the tiny preset in a process of its own; its JSON (one calibration for both)."""
    out = tmp / f"seed{seed}"
    calibration = json.dumps(str(tmp / "calibration.json"))
    code = (
        "import json, sys; from pathlib import Path; from cell.config import load_config; "
        "from cell.bench import run_cell_bench; "
        f"r = run_cell_bench(load_config(), preset='tiny', seed={seed}, out_dir=Path(sys.argv[1]),"
        " sets=[sys.argv[2]]); print(json.dumps({'plots': r['plots']}))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(out), f"perception.calibration_path={calibration}"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result: dict[str, Any] = json.loads((out / "bench.json").read_text())
    result["plots"] = json.loads(proc.stdout.strip().splitlines()[-1])["plots"]
    assert (out / "bench.md").read_text().startswith("cell bench (tiny)")
    return result


@pytest.fixture(scope="module")
def benches(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("bench")
    return [tiny_bench(tmp, 3), tiny_bench(tmp, 4)]


def test_every_metric_is_there_and_computed_from_the_run(benches: list[dict[str, Any]]) -> None:
    for r in benches:
        assert set(r) >= KEYS
        assert r["scenes"] == 2 and set(r["pellets_by_mode"]) == {"bin", "hole"}
        assert r["pellets"] == sum(run["present"] for run in r["runs"]) >= 5
        for key in ("orientation_error_deg", "position_error_mm"):
            assert r[key]["mean"] is not None and r[key]["p95"] >= r[key]["mean"] >= 0
        assert r["perception_ms"]["median"] > 0
        assert 0 < r["motion_share"] <= 1 and r["limit_ratio"] >= 1
        assert set(r["cycle_time_s"]) == {"bin", "hole"}
        assert r["pick_attempts"] >= r["placed"] > 0
        # the figures are the runs' own: the reports' simulated time adds up
        assert r["sim_time_s"] == pytest.approx(sum(run["sim_time_s"] for run in r["runs"]))
        base = r["baselines"]
        assert {"nayar", "otsu"} <= set(base["segmentation"])
        assert {"svd+fit", "pca_svr+fit", "svd+heuristic"} <= set(base["orientation"])
        assert base["database"]  # the database approach [10]
        # the paper's three figures, and a timeline of every scene
    assert all(Path(p).stat().st_size > 1000 for p in r["plots"])
    assert len(r["plots"]) == 3 + len(r["runs"])
    for mode, parts in r["cycle_breakdown_s"].items():
        # each placed pellet's time since the one before, by stage: at most the cycle
        assert parts is not None and 0 < sum(parts.values()) <= r["cycle_time_s"][mode] + 1e-6


def test_another_seed_gives_other_numbers(benches: list[dict[str, Any]]) -> None:
    a, b = benches
    assert a["seed"] != b["seed"]
    assert a["sim_time_s"] != b["sim_time_s"]
    assert a["orientation_error_deg"]["mean"] != b["orientation_error_deg"]["mean"]
