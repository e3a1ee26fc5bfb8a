"""`cell run`: start the sim + driver, a perception worker and the controller; supervise them."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cell.bus import keys
from cell.bus.session import open_session
from cell.cli.record import Recorder
from cell.config import CellConfig

logger = logging.getLogger(__name__)

MAX_RESTARTS = 5
STOP_GRACE_S = 10.0


@dataclass
class Child:
    """One supervised process."""

    name: str
    args: list[str]
    log: Path
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    history: list[int] = field(default_factory=list)

    def start(self) -> None:
        """(Re)start the process, appending its output to its log."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        out = self.log.open("ab")
        self.proc = subprocess.Popen(
            self.args, stdout=out, stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL
        )
        out.close()
        logger.info("started %s (pid %d)", self.name, self.proc.pid)

    def wait(self) -> None:
        """Wait for a process told to stop; kill it after the grace period."""
        if self.proc is None:
            return
        try:
            self.proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


def child_args(
    command: str, config: str | None, sets: list[str], endpoints: list[str],
    peer_listen: list[str]
) -> list[str]:
    """Arguments of a child: the same config and log level, connected where the launcher is."""
    level = logging.getLevelName(logging.getLogger().getEffectiveLevel())
    args = [sys.executable, "-m", "cell.cli", command, "--log-level", level]
    if config:
        args += ["--config", config]
    for s in sets:
        args += ["--set", s]
    peer = json.dumps(list(peer_listen))
    return args + ["--set", f"bus.listen={peer}", "--set", f"bus.connect={json.dumps(endpoints)}"]


def main(
    cfg: CellConfig,
    stop: threading.Event,
    config: str | None,
    sets: list[str],
    report: str | None,
    log_dir: str | None = None,
    truth: str | None = None,
    record: str | None = None,
) -> int:
    """Run the whole cell until the controller finishes; print a summary.

    With `record`, the run's bus goes to that MCAP file (`cell record`'s recorder on the
    launcher's own session, listening before any child starts).
    """
    console = Console(stderr=False)
    logs = Path(log_dir or tempfile.mkdtemp(prefix="monopick-"))
    logs.mkdir(parents=True, exist_ok=True)
    report_path = Path(report) if report else logs / "report.json"
    # the children join the launcher's own endpoint, or the bus it joined (a router)
    endpoints = list(cfg.bus.connect) or cfg.bus.listen[:1]
    # the sim's world snapshot: a restarted sim comes back to this run's world (a new run
    # starts from its seed, so an old file goes)
    world = logs / "sim-world.json"
    world.unlink(missing_ok=True)
    # the controller's parent, holding the same trust: its role (it may read sim/truth)
    with open_session(cfg.bus, listen=True, role="control") as session:
        children = {
            "sim": Child(
                "sim",
                child_args("sim", config, [*sets, f"sim.state_path={json.dumps(str(world))}"],
                           endpoints, cfg.bus.peer_listen),
                logs / "sim.log",
            ),
            **{
                f"perception-{i}": Child(
                    f"perception-{i}",
                    child_args("perception", config, sets, endpoints, cfg.bus.peer_listen)
                    + ["--name", str(i)],
                    logs / ("perception.log" if i == 0 else f"perception-{i}.log"),
                )
                for i in range(cfg.perception.workers)
            },
            "control": Child(
                "control",
                child_args("control", config, sets, endpoints, cfg.bus.peer_listen)
                + ["--report", str(report_path), "--events", str(logs / "events.jsonl")],
                logs / "control.log",
            ),
        }
        metrics: dict[str, Any] = {}
        lock = threading.Lock()

        def on_metrics(sample: Any) -> None:
            try:
                data = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            with lock:
                metrics.update(data)

        sub = session.declare_subscriber(keys.key(cfg.cell.id, keys.METRICS), on_metrics)
        try:
            recorder = Recorder(session, cfg, Path(record), source="cell run") if record else None
        except OSError as exc:
            print(f"cell: {record}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        for child in children.values():
            child.start()
        code = _supervise(children, stop, metrics, lock, console, cfg)
        sub.undeclare()
        if truth:
            from cell.bench.truth import save_truth  # ground truth is the bench's to read

            save_truth(session, cfg.cell.id, Path(truth))
        # all at once: the controller asks nothing of the others when it stops (it drops
        # what is in flight and writes its report)
        for child in children.values():
            if child.proc is not None and child.proc.poll() is None:
                child.proc.terminate()
        for child in children.values():
            child.wait()
        if recorder is not None:
            recorder.close()
            console.print(f"recording: {record} ({recorder.count} samples)")
    console.print(f"logs: {logs}")
    if report_path.exists():
        _summary(console, json.loads(report_path.read_text()), report_path)
    return code


def _supervise(
    children: dict[str, Child],
    stop: threading.Event,
    metrics: dict[str, Any],
    lock: threading.Lock,
    console: Console,
    cfg: CellConfig,
) -> int:
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
        disable=not console.is_terminal and bool(os.environ.get("CI")),
    )
    task = progress.add_task(f"placing ({cfg.placement.mode})", total=None, info="starting")
    code = 1
    with progress:
        while not stop.is_set():
            control = children["control"].proc
            assert control is not None
            rc = control.poll()
            if rc is not None:
                code = rc
                break
            for name, child in children.items():
                if name == "control":
                    continue
                assert child.proc is not None
                crc = child.proc.poll()
                if crc is not None:
                    if child.restarts >= MAX_RESTARTS:
                        logger.error("%s crashed %d times; giving up", name, child.restarts)
                        stop.set()
                        break
                    child.restarts += 1
                    child.history.append(crc)
                    logger.warning("%s exited with %s: restarting (%d)", name, crc, child.restarts)
                    child.start()
            with lock:
                present, placed = metrics.get("present"), metrics.get("placed", 0)
                info = (
                    f"retries {metrics.get('retries', 0)}  sim {metrics.get('sim_time_s', 0):.0f}s"
                )
            if present:
                progress.update(task, total=present, completed=placed, info=info)
            time.sleep(0.2)
    return code


def _summary(console: Console, report: dict[str, Any], path: Path) -> None:
    t = report["totals"]
    table = Table(title=f"monopick run — placement: {report['placement']}")
    for col in ("present", "placed", "failed", "skipped", "sim time (s)", "wall time (s)"):
        table.add_column(col, justify="right")
    table.add_row(
        str(t["present"]),
        str(t["placed"]),
        str(t["failed"]),
        str(t["skipped"]),
        f"{t['sim_time_s']:.1f}",
        f"{t['wall_time_s']:.1f}",
    )
    console.print(table)
    console.print(f"report: {path}")
