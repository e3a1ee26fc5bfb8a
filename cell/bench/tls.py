"""What mutual TLS costs: a capture's round trip and a bin cycle, TLS on and off, in one run.

Both buses are measured in the same run, interleaved (plain, TLS, plain, TLS ...), so
that the load of a shared machine falls on both alike. A capture is the largest message
on the critical path (a 640x480 frame, ~0.9 MB); a bin cycle is everything a placed
pellet costs, perception, planning and the bus included.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from cell.bench.runner import free_port, stop_processes
from cell.bus import keys
from cell.bus.certs import make_certs
from cell.bus.client import wait_alive
from cell.bus.session import open_session
from cell.config import BusSection, CellConfig

logger = logging.getLogger(__name__)

BUSES = ("tcp", "tls")
RUN_TIMEOUT_S = 900


def _argv(command: str, endpoint: str, certs: Path | None, *sets: str) -> list[str]:
    extra = [f"bus.tls_dir={json.dumps(str(certs))}"] if certs else []
    return [sys.executable, "-m", "cell.cli", command,
            "--set", f"bus.listen=[{json.dumps(endpoint)}]",
            *[a for s in (*sets, *extra) for a in ("--set", s)]]


@contextmanager
def _sim(endpoint: str, certs: Path | None, log: Path) -> Iterator[zenoh.Session]:
    """`cell sim` on `endpoint`, and a control session on it once the driver is up."""
    proc = subprocess.Popen(_argv("sim", endpoint, certs, "sim.pellets=10",
                                  'sim.idle_clock="wall"'),
                            stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    bus = BusSection(listen=[], connect=[endpoint], tls_dir=str(certs) if certs else None)
    session = open_session(bus, role="control")
    try:
        if not wait_alive(session, keys.key("demo", "alive/driver"), 60):
            raise RuntimeError(f"cell sim never came up: {log}")
        yield session
    finally:
        session.close()
        stop_processes([proc])


def capture_round_trips(session: zenoh.Session, n: int) -> list[float]:
    """Milliseconds from a camera/capture query to its whole reply, n times."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = list(session.get(keys.key("demo", keys.CAMERA_CAPTURE), timeout=20.0))
        ok = [r.ok for r in replies if r.ok is not None]
        if ok:
            ok[0].payload.to_bytes()
            out.append((time.perf_counter() - t0) * 1000)
    return out


def bin_cycle(endpoint: str, certs: Path | None, out: Path, seed: int,
              pellets: int) -> dict[str, Any]:
    """One `cell run` in bin mode; its totals and the mean cycle of a placed pellet."""
    report = out / "report.json"
    proc = subprocess.run(
        [*_argv("run", endpoint, certs, "placement.mode=\"bin\"", f"sim.seed={seed}",
                f"sim.pellets={pellets}"), "--report", str(report), "--logs", str(out / "logs")],
        capture_output=True, timeout=RUN_TIMEOUT_S, env=dict(os.environ))
    if proc.returncode != 0 or not report.exists():
        return {"ok": False, "returncode": proc.returncode}
    r = json.loads(report.read_text())
    placed = [p["cycle_time_s"] for p in r["pellets"] if p["result"] == "placed"]
    return {"ok": True, "placed": len(placed), "present": r["totals"]["present"],
            "cycle_s": statistics.mean(placed) if placed else None,
            "sim_s": r["totals"]["sim_time_s"], "wall_s": r["totals"]["wall_time_s"]}


def run_tls_bench(cfg: CellConfig, captures: int = 40, seeds: tuple[int, ...] = (0, 1, 2),
                  pellets: int = 6) -> dict[str, Any]:
    """Capture round trips and bin cycles with TLS off and on; returns plain data."""
    work = Path(tempfile.mkdtemp(prefix="monopick-tls-"))
    certs = work / "certs"
    make_certs(certs)
    result: dict[str, Any] = {"captures": captures, "pellets": pellets, "seeds": list(seeds),
                              "capture_ms": {b: [] for b in BUSES},
                              "cycles": {b: [] for b in BUSES}}
    for rnd in range(2):  # two rounds of captures, interleaved
        for bus in BUSES:
            endpoint = f"{bus}/127.0.0.1:{free_port()}"
            with _sim(endpoint, certs if bus == "tls" else None,
                      work / f"sim-{bus}-{rnd}.log") as session:
                capture_round_trips(session, 3)  # warm up the links and the renderer
                result["capture_ms"][bus] += capture_round_trips(session, captures // 2)
    for seed in seeds:
        for bus in BUSES:
            endpoint = f"{bus}/127.0.0.1:{free_port()}"
            out = work / f"run-{bus}-{seed}"
            out.mkdir()
            run = bin_cycle(endpoint, certs if bus == "tls" else None, out, seed, pellets)
            logger.info("bin seed %d on %s: %s", seed, bus, run)
            result["cycles"][bus].append({"seed": seed, **run})
    return result


def format_report(result: dict[str, Any]) -> str:
    """The TLS cost table."""
    lines = [f"TLS cost ({result['captures']} captures per bus; bin runs of "
             f"{result['pellets']} pellets, seeds {result['seeds']}; interleaved)",
             "| bus | capture round trip p50 / p95 ms | bin cycle per placed pellet s "
             "(mean of the runs) | placed / present | wall s per run |", "|---|---|---|---|---|"]
    for bus in BUSES:
        ms = sorted(result["capture_ms"][bus])
        p50 = statistics.median(ms) if ms else float("nan")
        p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))] if ms else float("nan")
        runs = [r for r in result["cycles"][bus] if r.get("ok")]
        cycles = [r["cycle_s"] for r in runs if r["cycle_s"] is not None]
        placed = sum(r["placed"] for r in runs)
        present = sum(r["present"] for r in runs)
        wall = statistics.mean(r["wall_s"] for r in runs) if runs else float("nan")
        cycle = statistics.mean(cycles) if cycles else float("nan")
        lines.append(f"| {bus} | {p50:.1f} / {p95:.1f} | {cycle:.2f} | {placed} / {present} "
                     f"| {wall:.0f} |")
    return "\n".join(lines)
