"""Fixtures that start real `cell` processes on loopback and a Zenoh session to talk to them."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cell.bench.calibration import config_calibration  # noqa: F401 (the tests' import)
from cell.bench.runner import stop_processes
from cell.bus.client import wait_alive
from cell.bus.codec import decode_object
from cell.bus.session import open_session
from cell.config import BusSection

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Cell:
    """A running cell process and a session connected to its bus."""

    proc: subprocess.Popen[bytes]
    session: zenoh.Session
    cell_id: str
    endpoint: str
    log: Path
    helpers: list[subprocess.Popen[bytes]] = field(default_factory=list)  # workers beside it

    def key(self, suffix: str) -> str:
        return f"cell/{self.cell_id}/{suffix}"


class States:
    """The robot/state samples (at `key`) a session receives."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.samples: list[dict[str, Any]] = []
        self.arrived = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.arrived:
            self.samples.append(decode_object(sample.payload.to_bytes()) or {})
            self.arrived.notify_all()

    def next(self, timeout: float = 10.0, after: int | None = None) -> dict[str, Any] | None:
        """The first state after the `after`-th (now, by default), or None by the timeout."""
        with self.arrived:
            n = len(self.samples) if after is None else after
            self.arrived.wait_for(lambda: len(self.samples) > n, timeout)
            return self.samples[n] if len(self.samples) > n else None

    def until(self, test: Any, timeout: float = 10.0) -> dict[str, Any] | None:
        """The first state from now on that passes `test`, or None by the timeout."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            state = self.next(left)
            if state is not None and test(state):
                return state
        return None


def start_cell(tmp: Path, command: str, *sets: str, cell_id: str = "t",
               tls_dir: Path | None = None) -> Cell:
    """Start `cell <command>` listening on a free loopback port; wait for the driver token.

    With `tls_dir` the bus is mutual TLS (`bus.tls_dir`) and the test's session is `control`.
    """
    endpoint = f"{'tls' if tls_dir else 'tcp'}/127.0.0.1:{free_port()}"
    if tls_dir is not None:
        sets = (*sets, f"bus.tls_dir={json.dumps(str(tls_dir))}")
    log = tmp / f"{command}.log"
    args = [
        sys.executable,
        "-m",
        "cell.cli",
        command,
        "--set",
        f"cell.id={json.dumps(cell_id)}",
        "--set",
        f"bus.listen=[{json.dumps(endpoint)}]",
        *[a for s in sets for a in ("--set", s)],
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        args, cwd=ROOT, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env
    )
    tls = str(tls_dir) if tls_dir is not None else None
    session = open_session(BusSection(listen=[], connect=[endpoint], tls_dir=tls), role="control")
    if not wait_alive(session, f"cell/{cell_id}/alive/driver", timeout=60):
        proc.kill()
        session.close()
        raise RuntimeError(f"driver never came up; log:\n{log.read_text()[-3000:]}")
    return Cell(proc, session, cell_id, endpoint, log)


def start_peer(cell: Cell, tmp: Path, command: str, *args: str,
               log: str | None = None) -> subprocess.Popen[bytes]:
    """Start `cell <command>` connected to the cell's bus (a worker or the controller beside it).

    Its output goes to `tmp/<log or command>.log`.
    """
    sets = [f"cell.id={json.dumps(cell.cell_id)}", "bus.listen=[]",
            f"bus.connect=[{json.dumps(cell.endpoint)}]"]
    argv = [sys.executable, "-m", "cell.cli", command, *[a for s in sets for a in ("--set", s)],
            *args]
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=(tmp / f"{log or command}.log").open("wb"),
                            stderr=subprocess.STDOUT, env=env)
    cell.helpers.append(proc)
    return proc


def run_control(cell: Cell, tmp: Path, calibration: Path, *sets: str,
                timeout: float) -> list[dict[str, Any]]:
    """`cell control` beside the cell's peers, with the shared calibration, until it ends
    (its exit code 0); the events it wrote."""
    args = ["--set", f"perception.calibration_path={json.dumps(str(calibration))}",
            *[a for s in sets for a in ("--set", s)],
            "--report", str(tmp / "report.json"), "--events", str(tmp / "events.jsonl")]
    control = start_peer(cell, tmp, "control", *args)
    try:
        rc = control.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail("cell control still running\n"
                    + (tmp / "control.log").read_text(errors="replace")[-3000:])
    assert rc == 0, (tmp / "control.log").read_text(errors="replace")[-3000:]
    return [json.loads(line) for line in (tmp / "events.jsonl").read_text().splitlines()]


def stop_cell(cell: Cell) -> None:
    """Stop the process and its helpers (SIGTERM, then kill) and close the session."""
    cell.session.close()
    stop_processes([*cell.helpers, cell.proc])


@pytest.fixture(scope="module")
def sim_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    """`cell sim` as a separate process with a small seeded scene, its clock keeping wall time."""
    cell = start_cell(tmp_path_factory.mktemp("sim"), "sim", "sim.pellets=4", "sim.seed=1",
                      'sim.idle_clock="wall"')
    yield cell
    stop_cell(cell)


def cell_run_args(tmp: Path, endpoint: str, calibration: Path, *sets: str) -> list[str]:
    """`cell run` on `endpoint` with a shared calibration, saving report, truth and logs in tmp."""
    return [
        sys.executable, "-m", "cell.cli", "run",
        "--set", f"bus.listen=[{json.dumps(endpoint)}]",
        "--set", f"perception.calibration_path={json.dumps(str(calibration))}",
        *[a for s in sets for a in ("--set", s)],
        "--report", str(tmp / "report.json"),
        "--truth", str(tmp / "truth.json"),
        "--logs", str(tmp / "logs"),
    ]  # fmt: skip
