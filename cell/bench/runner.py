"""Run seeded scenes end to end (`cell run` as a child process) and record what happened.

The bench is one more Zenoh peer on the run's bus. It reads the controller's `events`
and, at the moments that matter, the simulator's `sim/truth` — the bench may read the
truth; the controller and the perception workers never do:

- `perceived` (the pick area was seen): the truth of that instant, to score the
  detections (the arm is at rest at the view pose while the controller plans);
- `pick.started` / `pick.done`: which true pellet was aimed at, and which one is held
  after the lift (a physical outcome read from the simulator);
- at the start and at the end of the run: the whole scene (`--truth` of `cell run`).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from cell.bench.truth import query_truth
from cell.bus import keys
from cell.bus.client import wait_alive
from cell.bus.codec import BusError
from cell.bus.session import open_session
from cell.config import BusSection, load_config

logger = logging.getLogger(__name__)

BENCH_ID = "bench"
# the held pellet's truth after a change-over: stood up, or caught leaning
TRUTH_ON = {"perceived", "pick.started", "pick.done", "place.done", "changeover"}
RUN_TIMEOUT_S = 900.0  # one scene; a run that takes longer is killed and counted as such
PELLET_TIMEOUT_S = 45.0  # and at least this much wall time per pellet (a dense tray's 40)
STARTUP_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class Scene:
    """One unit of work: a seeded scene cleared into one placement mode."""

    mode: str
    seed: int
    pellets: int
    sets: tuple[str, ...] = ()  # extra `--set key=value` for this scene (e.g. a bigger plate)


class Probe:
    """Reads events of one run and the truth at the moments the metrics need."""

    def __init__(self, endpoint: str, cell_id: str, tls_dir: str | None = None) -> None:
        self.cell_id = cell_id
        self.session = open_session(BusSection(listen=[], connect=[endpoint], tls_dir=tls_dir),
                                    role="control")
        self.records: list[dict[str, Any]] = []
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._sub = self.session.declare_subscriber(
            keys.key(cell_id, keys.EVENTS), self._on_event
        )
        self._worker = threading.Thread(target=self._work, name="bench-probe", daemon=True)
        self._worker.start()

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(event, dict):
            self._queue.put(event)  # never query from a Zenoh callback

    def truth(self) -> dict[str, Any] | None:
        """The simulator's truth now, or None if it does not answer."""
        try:
            return query_truth(self.session, self.cell_id)
        except BusError as exc:
            logger.warning("sim/truth: %s", exc)
            return None

    def _work(self) -> None:
        while (event := self._queue.get()) is not None:
            record: dict[str, Any] = {"event": event}
            if event.get("kind") in TRUTH_ON:
                truth = self.truth()
                if truth is not None:
                    record["truth"] = {"stamp": truth.get("stamp"), "pellets": truth["pellets"]}
            self.records.append(record)

    def close(self) -> list[dict[str, Any]]:
        """Stop listening; the records in arrival order."""
        self._sub.undeclare()
        self._queue.put(None)
        self._worker.join(timeout=30.0)
        self.session.close()
        return self.records


def stop_processes(procs: Iterable[subprocess.Popen[bytes]], grace_s: float = 15.0) -> None:
    """SIGTERM every process still running, then wait; kill those past `grace_s`."""
    procs = list(procs)
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def free_port() -> int:
    """A TCP port free on loopback right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_scene(scene: Scene, base_sets: list[str], config: str | None, workdir: Path,
              timeout: float = RUN_TIMEOUT_S) -> dict[str, Any]:
    """Clear one scene with `cell run` and return everything the metrics need."""
    tag = f"{scene.mode}-{scene.seed}"
    out = workdir / tag
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sets = [
        *base_sets,
        f"cell.id={json.dumps(BENCH_ID)}",
        f"bus.listen=[{json.dumps(endpoint)}]",
        f"placement.mode={json.dumps(scene.mode)}",
        f"sim.seed={scene.seed}",
        f"sim.pellets={scene.pellets}",
        *scene.sets,
    ]
    args = [sys.executable, "-m", "cell.cli", "run"]
    if config:
        args += ["--config", config]
    for s in sets:
        args += ["--set", s]
    args += ["--report", str(out / "report.json"), "--truth", str(out / "truth.json"),
             "--logs", str(out / "logs")]
    env = dict(os.environ, PYTHONUNBUFFERED="1", CI=os.environ.get("CI", "true"))
    t0 = time.monotonic()
    with (out / "run.log").open("wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL)
    probe = Probe(endpoint, BENCH_ID, load_config(config, sets).bus.tls_dir)  # a TLS bench too
    initial = None
    try:
        if wait_alive(probe.session, keys.key(BENCH_ID, "alive/driver"), STARTUP_TIMEOUT_S):
            initial = probe.truth()
        try:
            rc: int | None = proc.wait(timeout=max(1.0, timeout - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            logger.error("%s: no end after %.0f s: stopped", tag, timeout)
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
            rc = None
    finally:
        records = probe.close()
        if proc.poll() is None:
            proc.kill()
    wall = time.monotonic() - t0
    (out / "probe.json").write_text(json.dumps({"initial": initial, "records": records}))

    def load(name: str) -> Any:
        path = out / name
        return json.loads(path.read_text()) if path.exists() else None

    return {
        "mode": scene.mode, "seed": scene.seed, "pellets": scene.pellets,
        "sets": list(scene.sets), "returncode": rc, "timed_out": rc is None, "wall_s": wall,
        "report": load("report.json"), "initial": initial, "final": load("truth.json"),
        "records": records, "dir": str(out),
    }


def run_scenes(scenes: list[Scene], base_sets: list[str], config: str | None,
               workdir: Path | None = None, progress: Any = None) -> list[dict[str, Any]]:
    """Run the scenes one after another (the machine has few cores: never side by side)."""
    root = workdir or Path(tempfile.mkdtemp(prefix="monopick-bench-"))
    results = []
    for k, scene in enumerate(scenes):
        logger.info("scene %d/%d: %s seed %d, %d pellets", k + 1, len(scenes), scene.mode,
                    scene.seed, scene.pellets)
        timeout = max(RUN_TIMEOUT_S, PELLET_TIMEOUT_S * scene.pellets)
        results.append(run_scene(scene, base_sets, config, root, timeout))
        if progress is not None:
            progress(k + 1, len(scenes), results[-1])
    return results
