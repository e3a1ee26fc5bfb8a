"""What watching costs: `cell run` wall time with and without a dashboard and a page on it.

    .venv/bin/python -m tests.e2e.dashboard_cost [--pairs 3] [--pellets 4] [--seed 3]

Pairs of the same seeded scene (the sim runs as fast as it can, so the wall time is what
the two cores give the cell), one run plain and one with `cell dashboard` joined to the
run's bus and Debian's headless Chromium showing its page for the whole run, the order
swapped every pair so that a drift of the machine falls on both. It prints each run's
wall time, pellets placed, the CPU seconds the dashboard and the browser spent while the
cell ran and the frames the page fetched, then the medians and the overhead (issue 14: at
most 5 %). A first plain run, not counted, warms the caches.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.e2e.conftest import config_calibration, free_port
from tests.e2e.test_dashboard import browser_page, start_dashboard, start_run

TICK = os.sysconf("SC_CLK_TCK")


def _procs() -> dict[int, tuple[int, str, float]]:
    """pid -> (parent, command line, CPU seconds) of every process readable."""
    out: dict[int, tuple[int, str, float]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, UnicodeDecodeError):
            continue
        out[int(entry)] = (int(stat[1]), cmd, (int(stat[11]) + int(stat[12])) / TICK)
    return out


def _children_cpu_s() -> float:
    """CPU seconds of the children this process reaped so far (and what they reaped)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def browser_cpu_s() -> float:
    """CPU seconds of the Chromium processes this process started (through playwright)."""
    table = _procs()
    mine, frontier = set(), [os.getpid()]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, _cmd, _cpu) in table.items():
            if ppid == parent and pid not in mine:
                mine.add(pid)
                frontier.append(pid)
    return sum(table[p][2] for p in mine if "chromium" in table[p][1])


def one_run(tmp: Path, calibration: Path, watched: bool, pellets: int, seed: int) -> dict[str, Any]:
    """One `cell run`, watched by a dashboard and a page or not: its wall time and costs."""
    tmp.mkdir(parents=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cell_id = f"cost-{os.getpid()}-{tmp.name}"
    sets = (f"sim.pellets={pellets}", f"sim.seed={seed}")
    out: dict[str, Any] = {"watched": watched}
    with contextlib.ExitStack() as stack:
        dash = page = None
        if watched:
            dash = start_dashboard(tmp, endpoint)
            stack.callback(dash.stop)
            page = stack.enter_context(browser_page(dash.url))
        before = (_procs()[dash.proc.pid][2], browser_cpu_s()) if dash is not None else (0, 0)
        started, reaped = time.monotonic(), _children_cpu_s()
        run = start_run(tmp, endpoint, cell_id, calibration, *sets)
        rc = run.wait(timeout=900)
        out["wall_s"] = time.monotonic() - started
        out["cell_cpu_s"] = _children_cpu_s() - reaped  # the launcher and what it reaped
        if dash is not None and page is not None:  # what they spent while the cell ran
            out["dashboard_cpu_s"] = _procs()[dash.proc.pid][2] - before[0]
            out["browser_cpu_s"] = browser_cpu_s() - before[1]
            out["frames"] = page.evaluate(
                "performance.getEntriesByType('resource')"
                ".filter(e => e.name.includes('/image/')).length")
    report = json.loads((tmp / "report.json").read_text())
    out.update(rc=rc, placed=report["totals"]["placed"])
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--pellets", type=int, default=4)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--no-warmup", dest="warmup", action="store_false",
                        help="count the first run too (it pays for cold caches)")
    args = parser.parse_args()
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="dashboard-cost-") as d:
        root = Path(d)
        calibration = config_calibration(root / "calibration.json")
        if args.warmup:  # the first run after a while pays for cold caches: not counted
            one_run(root / "warmup", calibration, False, args.pellets, args.seed)
        for i in range(args.pairs):
            for on in ((False, True) if i % 2 == 0 else (True, False)):
                run = one_run(root / f"{i}-{int(on)}", calibration, on, args.pellets,
                              args.seed)
                runs.append(run)
                print(json.dumps({k: round(v, 2) if isinstance(v, float) else v
                                  for k, v in run.items()}), file=sys.stderr, flush=True)
    plain = [r["wall_s"] for r in runs if not r["watched"]]
    watched = [r["wall_s"] for r in runs if r["watched"]]
    print("| run | wall s | placed | cell CPU s | dashboard CPU s | browser CPU s | frames |")
    print("|---|---|---|---|---|---|---|")
    for r in runs:
        extra = (f"{r['dashboard_cpu_s']:.1f} | {r['browser_cpu_s']:.1f} | {r['frames']}"
                 if r["watched"] else "– | – | –")
        print(f"| {'dashboard + page' if r['watched'] else 'plain'} | {r['wall_s']:.1f} | "
              f"{r['placed']}/{args.pellets} | {r['cell_cpu_s']:.1f} | {extra} |")
    m_plain, m_watched = statistics.median(plain), statistics.median(watched)
    mean = 100 * (statistics.mean(watched) / statistics.mean(plain) - 1)
    print(f"\nmedian wall: plain {m_plain:.1f} s, watched {m_watched:.1f} s: "
          f"{100 * (m_watched / m_plain - 1):+.1f} % (means {mean:+.1f} %)")
    watchers = statistics.mean(r["dashboard_cpu_s"] + r["browser_cpu_s"] for r in runs
                               if r["watched"])
    cell = statistics.mean(r["cell_cpu_s"] for r in runs if not r["watched"])
    print(f"CPU while the cell ran: dashboard + browser {watchers:.1f} s, the cell {cell:.1f} s "
          f"({100 * watchers / cell:.1f} % of the cell's)")
    return 0 if all(r["rc"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
