"""What planning a grid cycle's motions costs the driver, in one process (not a test).

The arm holds while the driver plans its next motion, so this time is on the cell's
critical path. Three grid cycles' moves (the pick view, a blended descent to a pellet,
the lift, a free-yaw approach and descent into a pocket, up and to the tray view), planned
from the driver's own start each time; the minimum over `--runs` of each move's wall time,
and the motions' durations (equal across versions when only the planning got quicker).

    PYTHONPATH=$PWD .venv/bin/python -m tests.drivers.plan_cost --runs 3
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from typing import Any

from cell.bus.messages import MoveStep
from cell.config import CellConfig
from cell.stations import Stations
from drivers.bullet.kuka_model import load_kuka
from drivers.bullet.sim_kuka import SimKuka
from sim.world import World
from trees.common import APPROACH_DZ, SAFE_Z, blended, down, pick_view
from trees.placement.grid import tray_view

PELLETS = ((0.05, 0.02), (-0.06, 0.08), (0.09, -0.05))  # xy in the pick area


def cycle_moves(cfg: CellConfig) -> list[list[dict[str, Any]]]:
    """The move bodies of three grid cycles, in order."""
    tray = Stations.from_config(cfg).grid
    out = []
    for k, (px, py) in enumerate(PELLETS):
        gx, gy = tray.slot_xy(k)
        out += [
            [pick_view(cfg)],
            blended(down(px, py, 0.08, 0.3), down(px, py, 0.028, 0.3, linear=True)),
            [down(px, py, SAFE_Z, 0.3, linear=True)],
            blended(down(gx, gy, 0.06 + APPROACH_DZ, 0.0, free_yaw=True),
                    down(gx, gy, 0.06, 0.0, linear=True, free_yaw=True)),
            blended(down(gx, gy, SAFE_Z, 0.0, linear=True, free_yaw=True), tray_view(cfg)),
        ]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    cfg = CellConfig()
    world = World(cfg, functools.partial(load_kuka, cfg=cfg))
    world.reset(pellets=0)
    robot = SimKuka(world, cfg)
    robot.connect()
    moves = cycle_moves(cfg)
    best: list[float] = [float("inf")] * len(moves)
    durations: list[float] = []
    for _ in range(args.runs):
        q0, width = robot.plan_start()
        durations = []
        for i, bodies in enumerate(moves):
            steps = [MoveStep(**{k: v for k, v in b.items() if k != "blend"}) for b in bodies]
            t0 = time.perf_counter()
            samples, _ = robot.plan_path(steps, q0, width)
            best[i] = min(best[i], time.perf_counter() - t0)
            durations.append(round(float(samples[0][-1]), 3))
            q0 = samples[1][-1]
    print(json.dumps({"plan_ms": [round(b * 1e3, 1) for b in best],
                      "plan_ms_total": round(sum(best) * 1e3, 1),
                      "motion_s_total": round(sum(durations), 3), "motion_s": durations}))
    world.close()


if __name__ == "__main__":
    main()
