"""Sim benchmark: physics real-time factor and render time per frame, at 10 and 40 pellets."""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from typing import Any

import numpy as np
import pybullet as p

from cell.config import CellConfig
from sim.render import capture_pose
from sim.world import World

logger = logging.getLogger(__name__)


def _nudge(world: World, rng: np.random.Generator, share: float = 0.3) -> int:
    """Set a share of the pellets sliding (as a push would) so the solver has work to do."""
    moved = 0
    for info in world.pellets:
        if rng.random() < share:
            v = rng.uniform(-0.15, 0.15, size=2)
            p.resetBaseVelocity(info.body, [float(v[0]), float(v[1]), 0.0], [0, 0, 0],
                                physicsClientId=world.client)
            moved += 1
    return moved


def bench_physics(world: World, steps: int, seed: int) -> dict[str, float]:
    """Sim seconds per wall second over `steps` steps, with some pellets kept moving."""
    rng = np.random.default_rng(seed)
    wall = 0.0
    done = 0
    chunk = 250
    while done < steps:
        n = min(chunk, steps - done)
        _nudge(world, rng)
        t0 = time.perf_counter()
        world.step(n)
        wall += time.perf_counter() - t0
        done += n
    sim = steps * world.dt
    return {"steps": steps, "sim_s": sim, "wall_s": wall, "rtf": sim / wall,
            "step_ms": 1000 * wall / steps}


def bench_render(world: World, frames: int, shadows: bool) -> float:
    """Median ms to render one capture-pose frame at the configured camera size."""
    T = capture_pose(world.cfg)
    world.render(T, frame_index=0)  # warm the caches (rays, noise bank)
    times = []
    for k in range(frames):
        t0 = time.perf_counter()
        if shadows:
            world.render(T, frame_index=k)
        else:
            world.render_debug(T, frame_index=k, shadows=False)
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times)


def run_sim_bench(cfg: CellConfig, steps: int = 2000, frames: int = 9,
                  counts: tuple[int, ...] = (10, 40)) -> dict[str, Any]:
    """Measure the physics real-time factor and render times; returns plain data."""
    out: dict[str, Any] = {"physics_hz": cfg.sim.physics_hz,
                           "camera": [cfg.camera.width, cfg.camera.height], "runs": {}}
    with World(cfg) as world:
        for n in counts:
            t0 = time.perf_counter()
            world.reset(seed=cfg.sim.seed, pellets=n)
            reset_s = time.perf_counter() - t0
            render_ms = bench_render(world, frames, shadows=True)
            plain_ms = bench_render(world, frames, shadows=False)
            phys = bench_physics(world, steps, cfg.sim.seed)
            out["runs"][str(n)] = {"pellets": n, "reset_s": reset_s, **phys,
                                   "render_ms": render_ms, "render_no_shadow_ms": plain_ms}
            logger.info("%d pellets: rtf %.1f, render %.0f ms (%.0f without shadows)", n,
                        phys["rtf"], render_ms, plain_ms)
    return out


def format_report(result: dict[str, Any]) -> str:
    """A short table of the benchmark result."""
    lines = [f"sim bench ({result['physics_hz']} Hz physics, "
             f"{result['camera'][0]}x{result['camera'][1]} frames)",
             f"{'pellets':>8} {'RTF':>8} {'step ms':>8} {'render ms':>10} {'no shadow':>10}"
             f" {'reset s':>8}"]
    for r in result["runs"].values():
        lines.append(f"{r['pellets']:>8} {r['rtf']:>8.1f} {r['step_ms']:>8.3f} "
                     f"{r['render_ms']:>10.1f} {r['render_no_shadow_ms']:>10.1f} "
                     f"{r['reset_s']:>8.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Run the sim benchmark and print a table (or JSON)."""
    from cell.config import load_config

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--config", default=None, help="TOML file merged over the default")
    parser.add_argument("--set", action="append", default=[], help="key=value override")
    parser.add_argument("--steps", type=int, default=2000, help="physics steps per run")
    parser.add_argument("--frames", type=int, default=9, help="frames rendered per run")
    parser.add_argument("--pellets", type=int, nargs="+", default=[10, 40])
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.set)
    result = run_sim_bench(cfg, args.steps, args.frames, tuple(args.pellets))
    print(json.dumps(result, indent=2) if args.json else format_report(result))


if __name__ == "__main__":
    main()
