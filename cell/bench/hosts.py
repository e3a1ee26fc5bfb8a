"""One cell over several hosts behind a Zenoh router, on delayed links or on loopback.

The fabric of a site: `cell router` on the first host, and one cell spread over four
more — the sim, two perception workers, the controller — each joining the router as a
Zenoh client. With a delay, every host's link to the router passes a relay that holds
each chunk `delay` ± `jitter` each way (`cell.bench.relay`; these kernels have no
netem). On a `local` site the same processes run on this host's loopback with no relay,
the baseline.

`cell bench hosts` (root, iproute2) runs seeded scenes both ways, side by side: the
cycle per placed pellet on the sim clock, which keeps wall time while the software
thinks and waits, so the links' delay counts in it as on a real site. The cycle is the
run report's: a placed pellet's, from its first push or pick to its placement, by stage.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cell.bench.netns import Site, local_site, make_site, wait_for_line
from cell.bench.runner import free_port, stop_processes

HOSTS = ("router", "sim", "w1", "w2", "ctl")
WORKERS = ("w1", "w2")
START_TIMEOUT_S = 120.0
RUN_TIMEOUT_S = 420.0


class Fabric:
    """The router of a site and the endpoint each host reaches it at."""

    def __init__(self, site: Site, logs: Path, delay_s: float = 0.0,
                 jitter_s: float = 0.0) -> None:
        self.site, self.logs = site, logs
        logs.mkdir(parents=True, exist_ok=True)
        router = site.hosts["router"]
        self.port = free_port() if site.local else 7447
        self.router = f"tcp/{router}:{self.port}"
        self.ends = dict.fromkeys(site.hosts, self.router)
        listen = ["--listen", self.router]
        if not site.local:
            listen += ["--listen", f"tcp/127.0.0.1:{self.port}"]
        log = logs / "router.log"
        proc = site.cell("router", log, "router", *listen)
        if not wait_for_line(log, "listening on", START_TIMEOUT_S, proc):
            raise RuntimeError(f"cell router did not start:\n{log.read_text()[-2000:]}")
        if delay_s > 0:
            pairs: list[str] = []
            for host in site.hosts:
                relay_port = free_port() if site.local else 7500 + len(pairs) // 2
                self.ends[host] = f"tcp/{router}:{relay_port}"
                pairs += ["--pair", f"{router}:{relay_port}=127.0.0.1:{self.port}"]
            log = logs / "relay.log"
            proc = site.start("router", [sys.executable, "-m", "cell.bench.relay", *pairs,
                                         "--delay", str(delay_s), "--jitter", str(jitter_s)],
                              log, stdin=subprocess.PIPE)
            if not wait_for_line(log, "ready", START_TIMEOUT_S, proc):
                raise RuntimeError(f"the relay did not start:\n{log.read_text()[-2000:]}")

    def join(self, host: str, cell_id: str) -> list[str]:
        """Flags of a process on `host` that joins the router as a client of cell `cell_id`."""
        return ["--mode", "client", "--connect", self.ends[host],
                "--set", f"cell.id={json.dumps(cell_id)}"]

    def run_cell(self, cell_id: str, seed: int, pellets: int, calibration: Path, out: Path,
                 fault: Callable[[Fabric, Path], None] | None = None) -> dict[str, Any]:
        """Clear one seeded scene with the cell spread over the hosts; its figures.

        `fault(fabric, events_file)` runs once the controller is started (it waits for
        what it needs in the events file, then breaks something).
        """
        out.mkdir(parents=True, exist_ok=True)
        site = self.site
        perception = ["--set", f"perception.calibration_path={json.dumps(str(calibration))}",
                      "--set", "perception.request_timeout_s=3.0"]
        sim_log = out / "sim.log"
        sim = site.cell("sim", sim_log, "sim", *self.join("sim", cell_id),
                        "--set", f"sim.pellets={pellets}", "--set", f"sim.seed={seed}",
                        "--set", 'sim.idle_clock="wall"')
        workers = [(site.cell(w, out / f"{w}.log", "perception", "--name", w,
                              *self.join(w, cell_id), *perception), w) for w in WORKERS]
        try:
            if not wait_for_line(sim_log, "sim driver ready", START_TIMEOUT_S, sim):
                raise RuntimeError(f"the sim did not start:\n{sim_log.read_text()[-2000:]}")
            for proc, w in workers:
                log = out / f"{w}.log"
                if not wait_for_line(log, f"perception worker {w} ready", START_TIMEOUT_S, proc):
                    raise RuntimeError(f"worker {w} did not start:\n{log.read_text()[-2000:]}")
            report, events, log = out / "report.json", out / "events.jsonl", out / "control.log"
            started = time.monotonic()
            control = site.cell("ctl", log, "control", *self.join("ctl", cell_id), *perception,
                                "--report", str(report), "--events", str(events))
            if fault is not None:
                fault(self, events)
            code = control.wait(timeout=RUN_TIMEOUT_S)
            wall = time.monotonic() - started
            if code != 0:
                raise RuntimeError(f"cell control exited {code}:\n{log.read_text()[-3000:]}")
            truth = out / "truth.json"
            probe = site.start("ctl", [sys.executable, "-m", "cell.bench.truth", "--connect",
                                       self.ends["ctl"], "--cell", cell_id, "--out", str(truth)],
                               out / "truth.log")
            if probe.wait(timeout=60) != 0:
                raise RuntimeError((out / "truth.log").read_text()[-2000:])
        finally:
            stop_processes([sim, *(p for p, _ in workers)])
        result = json.loads(report.read_text())
        totals = result["totals"]
        cycles = [p["cycle_time_s"] for p in result["pellets"]
                  if p["result"] == "placed" and p.get("cycle_time_s") is not None]
        pellets_truth = json.loads(truth.read_text())["pellets"]
        lines = [json.loads(line) for line in events.read_text().splitlines() if line.strip()]
        return {
            "seed": seed, "pellets": pellets, "wall_s": round(wall, 2),
            "in_bin": sum(1 for p in pellets_truth if p["location"] == "bin"),
            "placed": totals["placed"], "sim_time_s": totals["sim_time_s"],
            "cycle_s": round(statistics.mean(cycles), 3) if cycles else None,
            "breakdown_s": totals.get("cycle_breakdown_s"),
            "frames_by_worker": totals.get("frames_by_worker"),
            "retries": [e["reason"] for e in lines if e.get("kind") == "perception.retry"],
        }


def run_hosts_bench(seeds: int = 2, pellets: int = 8, delay_s: float = 0.010,
                    jitter_s: float = 0.002) -> dict[str, Any]:
    """The same seeded scenes on loopback and over delayed links between namespaces."""
    from cell.bench.calibration import config_calibration

    logs = Path(tempfile.mkdtemp(prefix="monopick-hosts-"))
    calibration = config_calibration(logs / "calibration.json")
    result: dict[str, Any] = {"pellets": pellets, "delay_s": delay_s, "jitter_s": jitter_s,
                              "logs": str(logs), "runs": {}}
    for name, site in (("loopback", local_site(HOSTS)), ("10 ms links", None)):
        site = site or make_site(HOSTS)
        try:
            fabric = Fabric(site, logs / name.replace(" ", "-"),
                            0.0 if site.local else delay_s, jitter_s)
            result["runs"][name] = [
                fabric.run_cell("hosts", seed, pellets, calibration,
                                logs / name.replace(" ", "-") / f"seed-{seed}")
                for seed in range(seeds)]
        finally:
            site.close()
    return result


def format_report(result: dict[str, Any]) -> str:
    """The figures as markdown."""
    lines = [f"one cell over five hosts (router, sim, two workers, controller), "
             f"{result['pellets']} pellets a scene; links {result['delay_s'] * 1000:.0f} ± "
             f"{result['jitter_s'] * 1000:.0f} ms each way", "",
             "| links | seeds | placed (truth) | cycle per pellet, sim s (median of the seeds', "
             "range) | capture | perception | gripper | push | wall s per scene |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, runs in result["runs"].items():
        cycles = [r["cycle_s"] for r in runs if r["cycle_s"] is not None] or [float("nan")]

        def stage(key: str, runs: list[dict[str, Any]] = runs) -> str:
            return f"{statistics.median((r['breakdown_s'] or {}).get(key, 0) for r in runs):.2f}"

        lines.append(f"| {name} | {len(runs)} | {sum(r['in_bin'] for r in runs)}/"
                     f"{sum(r['pellets'] for r in runs)} | {statistics.median(cycles):.2f} "
                     f"({min(cycles):.2f}–{max(cycles):.2f}) | {stage('capture')} | "
                     f"{stage('perception')} | {stage('gripper')} | {stage('push')} | "
                     f"{statistics.median(r['wall_s'] for r in runs):.1f} |")
    return "\n".join(lines)
