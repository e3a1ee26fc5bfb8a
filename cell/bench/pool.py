"""A pool of perception workers on one bus: frames per second by pool size, and fail-over.

`cell bench perception --workers 1,2`. Seeded 10-pellet frames are rendered once from the
capture pose; for each pool size that many `cell perception` processes are started on a
loopback bus, and a requester keeps one `perception/detect` per worker in flight through
the controller's own pooled query (`cell.bus.pool.PooledGet`), each frame with the true
camera in its header (no calibration file needed). Frames per second are the frames
answered over the wall time, everything on the path included: encode, the bus, the
worker's decode and perception, the reply.

Fail-over: with two workers, requests go one after another; right after one is sent its
worker is killed (SIGKILL). The figure is the time from the kill to that request's
answer from the other worker: the token's loss seen, the request sent again, served.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from cell.bench.runner import free_port, stop_processes
from cell.bus import keys
from cell.bus.codec import decode, encode
from cell.bus.messages import frame_message
from cell.bus.pool import PooledGet, WorkerPool
from cell.bus.session import open_session, track_alive
from cell.config import BusSection, CellConfig

logger = logging.getLogger(__name__)

CELL = "bench-pool"
START_TIMEOUT_S = 120.0
REQUEST_TIMEOUT_S = 30.0


def render_frames(cfg: CellConfig, frames: int, seed: int, pellets: int = 10
                  ) -> list[tuple[bytes, bytes]]:
    """Seeded frames from the capture pose as a detect request carries them (pixels, header)."""
    from sim.render import capture_pose
    from sim.world import World

    out = []
    T = capture_pose(cfg)
    with World(cfg) as world:
        for k in range(frames):
            world.reset(seed + k, pellets)
            frame = world.render_debug(T, frame_index=k)
            pixels, header = frame_message(frame.rgb, k, float(k), np.eye(4))
            att = {**json.loads(header), "camera": {
                "K": np.asarray(frame.K).reshape(-1).tolist(),
                "T_world_camera": np.asarray(frame.T_world_camera).reshape(-1).tolist()}}
            out.append((pixels, encode(att)))
    return out


class _Pool:
    """`n` worker processes on the bench's bus and the pool that follows their tokens."""

    def __init__(self, session: zenoh.Session, endpoint: str, logs: Path, names: Sequence[str]
                 ) -> None:
        self.pool = WorkerPool()
        self.alive: set[str] = set()
        self.changed = threading.Condition()
        prefix = keys.key(CELL, f"{keys.ALIVE}/")

        def on_alive(sample: zenoh.Sample) -> None:
            with self.changed:
                name, present = track_alive(self.alive, sample, prefix)
                self.pool.seen(name, present)
                self.changed.notify_all()

        self._sub = session.liveliness().declare_subscriber(prefix + "**", on_alive,
                                                            history=True)
        self.logs, self.endpoint = logs, endpoint
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        for name in names:
            self.start(name)

    def start(self, name: str) -> None:
        """Start worker `name` and wait for its token."""
        sets = [f"cell.id={json.dumps(CELL)}", "bus.listen=[]",
                f"bus.connect={json.dumps([self.endpoint])}"]
        argv = [sys.executable, "-m", "cell.cli", "perception", "--name", name,
                *[a for s in sets for a in ("--set", s)]]
        log = (self.logs / f"{name}.log").open("ab")
        self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL)
        log.close()
        with self.changed:
            if not self.changed.wait_for(lambda: f"perception/{name}" in self.alive,
                                         START_TIMEOUT_S):
                raise RuntimeError(f"perception worker {name} never came up; see {self.logs}")

    def kill(self, name: str) -> None:
        """SIGKILL worker `name`."""
        proc = self.procs.pop(name)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def close(self) -> None:
        """Stop every worker."""
        stop_processes(self.procs.values())
        self._sub.undeclare()


def _detect(session: zenoh.Session, pool: WorkerPool, frame: tuple[bytes, bytes]) -> PooledGet:
    return PooledGet(session, CELL, keys.PERCEPTION_DETECT, frame[0], frame[1],
                     REQUEST_TIMEOUT_S, pool)


def _check(raw: Any) -> None:
    body = decode(raw.payload)
    if not isinstance(body, dict) or body.get("ok") is False or "pellets" not in body:
        raise RuntimeError(f"perception/detect answered {str(body)[:200]}")


def throughput(session: zenoh.Session, pool: WorkerPool, frames: list[tuple[bytes, bytes]],
               workers: int, rounds: int) -> dict[str, Any]:
    """Frames per second with `workers` requests in flight, and each request's latency."""
    todo = [frames[k % len(frames)] for k in range(len(frames) * rounds)]
    for frame in todo[:workers]:  # warm up each worker once (model load, first calls)
        _check(_detect(session, pool, frame).wait())
    latencies: list[float] = []
    in_flight: list[tuple[PooledGet, float]] = []
    t0 = time.perf_counter()
    while todo or in_flight:
        while todo and len(in_flight) < workers:
            in_flight.append((_detect(session, pool, todo.pop()), time.perf_counter()))
        still = []
        for get, sent in in_flight:
            raw = get.poll()
            if raw is None:
                still.append((get, sent))
                continue
            _check(raw)
            latencies.append((time.perf_counter() - sent) * 1000)
        in_flight = still
        time.sleep(0.0005)
    wall = time.perf_counter() - t0
    return {"workers": workers, "frames": len(latencies), "wall_s": round(wall, 3),
            "fps": round(len(latencies) / wall, 2),
            "latency_ms_p50": round(statistics.median(latencies), 1),
            "latency_ms_max": round(max(latencies), 1)}


def failover(session: zenoh.Session, workers: _Pool, frames: list[tuple[bytes, bytes]],
             trials: int) -> dict[str, Any]:
    """Kill the worker of a request just sent; the time until another worker answers it."""
    times: list[float] = []
    for k in range(trials):
        get = _detect(session, workers.pool, frames[k % len(frames)])
        victim = get.worker
        assert victim is not None
        killed = time.perf_counter()
        workers.kill(victim)
        _check(get.wait())
        times.append((time.perf_counter() - killed) * 1000)
        if get.answered_by == victim:
            raise RuntimeError(f"the killed worker {victim} answered")
        workers.start(victim)  # back for the next trial
    return {"trials": trials, "ms": [round(t, 1) for t in times],
            "ms_median": round(statistics.median(times), 1)}


def run_pool_bench(cfg: CellConfig, workers: Sequence[int] = (1, 2), frames: int = 10,
                   rounds: int = 4, seed: int = 0, trials: int = 5) -> dict[str, Any]:
    """Frames per second for each pool size, and the fail-over time of a killed worker."""
    data = render_frames(cfg, frames, seed)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = Path(tempfile.mkdtemp(prefix="monopick-pool-"))
    result: dict[str, Any] = {"frames": frames, "rounds": rounds, "seed": seed,
                              "cpus": os.cpu_count(), "logs": str(logs), "sizes": []}
    with open_session(BusSection(listen=[endpoint]), listen=True, role="control") as session:
        for n in workers:
            pool = _Pool(session, endpoint, logs, [f"w{i}" for i in range(n)])
            try:
                result["sizes"].append(throughput(session, pool.pool, data, n, rounds))
                logger.info("%d workers: %s", n, result["sizes"][-1])
                if n >= 2 and "failover" not in result:
                    result["failover"] = failover(session, pool, data, trials)
            finally:
                pool.close()
    return result


def format_report(result: dict[str, Any]) -> str:
    """The figures as markdown."""
    lines = [f"perception pool: {result['frames']} seeded 10-pellet frames x {result['rounds']} "
             f"rounds, one detect in flight per worker, {result['cpus']} CPUs", "",
             "| workers | frames/s | latency p50 (ms) | latency max (ms) |", "|---|---|---|---|"]
    lines += [f"| {s['workers']} | {s['fps']} | {s['latency_ms_p50']} | {s['latency_ms_max']} |"
              for s in result["sizes"]]
    if "failover" in result:
        f = result["failover"]
        lines += ["", f"fail-over from a killed worker (kill -> the other's answer), "
                      f"{f['trials']} trials: median {f['ms_median']} ms ({f['ms']})"]
    return "\n".join(lines)
