"""`cell run --record`, then `cell report` and `cell replay` of the recording (issue 14).

The report rebuilt from the recording equals the run's own (but the wall time, which
the controller's clock and the report's start apart), and a replay seen by a plain
Zenoh subscriber carries as many `place.done` events as the run placed pellets.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from cell.bus import keys
from cell.bus.session import open_session
from cell.config import BusSection
from tests.e2e.conftest import ROOT, cell_run_args, free_port

pytestmark = pytest.mark.e2e

PELLETS = 3
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def test_a_recorded_run_reports_and_replays_as_it_ran(tmp_path: Path) -> None:
    recording = tmp_path / "run.mcap"
    args = cell_run_args(tmp_path, f"tcp/127.0.0.1:{free_port()}", tmp_path / "cal.json",
                         f"sim.pellets={PELLETS}", "sim.seed=3") + ["--record", str(recording)]
    run = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env=ENV)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    own = json.loads((tmp_path / "report.json").read_text())
    assert own["totals"]["placed"] == PELLETS

    cli = [sys.executable, "-m", "cell.cli"]
    rebuilt_path = tmp_path / "rebuilt.json"
    subprocess.run([*cli, "report", str(recording), "--out", str(rebuilt_path)], check=True,
                   cwd=tmp_path, env=ENV, capture_output=True, timeout=120)
    rebuilt = json.loads(rebuilt_path.read_text())
    for report in (own, rebuilt):
        report["totals"].pop("wall_time_s")
    assert rebuilt == own

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    placed: list[dict[str, object]] = []
    got = threading.Condition()

    def on_event(sample: zenoh.Sample) -> None:
        event = json.loads(sample.payload.to_bytes())
        with got:
            if event.get("kind") == "place.done":
                placed.append(event)
            got.notify_all()

    with open_session(BusSection(listen=[endpoint]), listen=True) as watcher:
        watcher.declare_subscriber("cell/demo/" + keys.EVENTS, on_event)
        replay = subprocess.run(
            [*cli, "replay", str(recording), "--speed", "20", "--set",
             f"bus.connect={json.dumps([endpoint])}"],
            cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
        assert replay.returncode == 0, replay.stderr[-3000:]
        with got:
            assert got.wait_for(lambda: len(placed) >= PELLETS, timeout=10.0), len(placed)
    assert len(placed) == PELLETS
    assert "not replayed" not in replay.stdout or "robot/estop" in replay.stdout
