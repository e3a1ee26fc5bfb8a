"""Static bodies of the cell (table, tray, stations, calibration board) and their geometry.

The stations' dimensions come from `cell/stations.py`, the one home the controller reads
too; what stays here is what only the simulation needs: the table, colours, mesh detail.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pybullet as p

from cell.config import CellConfig
from cell.stations import Board, GridTray, HolePlate
from cell.stations import Stations as Geometry

logger = logging.getLogger(__name__)

TABLE_SIZE = (1.6, 1.3)
TABLE_THICKNESS = 0.04
FLOOR_Z = -0.75

TABLE_RGBA = (0.74, 0.72, 0.68, 1.0)
TRAY_RGBA = (0.52, 0.53, 0.56, 1.0)
CHANGEOVER_RGBA = (0.62, 0.68, 0.76, 1.0)
BIN_RGBA = (0.28, 0.42, 0.62, 1.0)
GRID_RGBA = (0.82, 0.68, 0.44, 1.0)
GRID_FLOOR_RGBA = (0.42, 0.33, 0.20, 1.0)
HOLE_PLATE_RGBA = (0.16, 0.18, 0.22, 1.0)
PIPE_RGBA = (0.95, 0.93, 0.86, 1.0)

PIPE_SEGMENTS = 20

Box = tuple[Sequence[float], Sequence[float], Sequence[float]]  # half extents, position, quat


@dataclass
class Stations:
    """Body ids of the static parts of the cell and their geometry."""

    table: int = -1
    floor: int = -1
    bodies: dict[str, int] = field(default_factory=dict)
    layout: dict[str, Any] = field(default_factory=dict)


def _compound(
    client: int, boxes: list[Box], rgba: Sequence[float], base: Sequence[float],
    collide: bool = True,
) -> int:
    """One static body made of boxes given in a frame at `base` (x, y, z)."""
    halves = [list(b[0]) for b in boxes]
    poss = [list(b[1]) for b in boxes]
    quats = [list(b[2]) for b in boxes]
    n = len(boxes)
    col = -1
    if collide:
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * n, halfExtents=halves, collisionFramePositions=poss,
            collisionFrameOrientations=quats, physicsClientId=client,
        )
    vis = p.createVisualShapeArray(
        [p.GEOM_BOX] * n, halfExtents=halves, visualFramePositions=poss,
        visualFrameOrientations=quats, physicsClientId=client,
    )
    body = p.createMultiBody(0, col, vis, basePosition=list(base), physicsClientId=client)
    p.changeVisualShape(body, -1, rgbaColor=list(rgba), specularColor=[0, 0, 0],
                        physicsClientId=client)
    if collide:
        p.changeDynamics(body, -1, lateralFriction=0.6, restitution=0.0, physicsClientId=client)
    return body


_Q0 = (0.0, 0.0, 0.0, 1.0)


def _open_box(inner: float, height: float, wall: float, floor: float) -> list[Box]:
    """Boxes of a square open box (floor + 4 walls) around the local origin."""
    h, o = inner / 2, inner / 2 + wall / 2
    boxes: list[Box] = []
    if floor > 0:
        boxes.append(((h + wall, h + wall, floor / 2), (0, 0, floor / 2), _Q0))
    wz = height / 2
    boxes += [
        ((h + wall, wall / 2, wz), (0, o, wz), _Q0),
        ((h + wall, wall / 2, wz), (0, -o, wz), _Q0),
        ((wall / 2, h, wz), (o, 0, wz), _Q0),
        ((wall / 2, h, wz), (-o, 0, wz), _Q0),
    ]
    return boxes


def _pipe(inner_radius: float, wall: float, height: float, z0: float) -> list[Box]:
    """A ring of box segments whose inner faces touch a circle of inner_radius."""
    n = PIPE_SEGMENTS
    rc = inner_radius + wall / 2
    half_w = (inner_radius + wall) * math.tan(math.pi / n) * 1.02
    boxes: list[Box] = []
    for k in range(n):
        a = 2 * math.pi * k / n
        quat = p.getQuaternionFromEuler([0, 0, a])
        boxes.append(((wall / 2, half_w, height / 2),
                      (rc * math.cos(a), rc * math.sin(a), z0 + height / 2), quat))
    return boxes


def build_stations(client: int, cfg: CellConfig) -> Stations:
    """Create every static body of the cell and return their ids and geometry."""
    lay, geo = cfg.layout, Geometry.from_config(cfg)
    st = Stations()
    half = [TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2, TABLE_THICKNESS / 2]
    st.table = _compound(client, [(half, (0, 0, 0), _Q0)], TABLE_RGBA, (0, 0, -half[2]))
    plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    st.floor = p.createMultiBody(0, plane, -1, basePosition=[0, 0, FLOOR_Z],
                                 physicsClientId=client)
    p.changeDynamics(st.floor, -1, lateralFriction=0.6, physicsClientId=client)
    L: dict[str, Any] = {
        "table": {"top_z": 0.0, "size": list(TABLE_SIZE)},
        "floor_z": FLOOR_Z,
        "robot_base": [lay.robot_base[0], lay.robot_base[1], 0.0],
    }
    b = st.bodies

    tray = geo.tray
    s = tray.size
    b["tray"] = _compound(client, _open_box(s, tray.rim_height, tray.rim_thickness, 0.0),
                          TRAY_RGBA, (0, 0, 0))
    L["pick_area"] = {"center": [0.0, 0.0, 0.0], "size": [s, s], "rim_height": tray.rim_height,
                      "rim_thickness": tray.rim_thickness}

    ped = geo.pedestal
    (cx, cy), hc, top = ped.centre, ped.size / 2, ped.top_z
    b["changeover"] = _compound(client, [((hc, hc, top / 2), (0, 0, top / 2), _Q0)],
                                CHANGEOVER_RGBA, (cx, cy, 0))
    L["changeover"] = {"center": [cx, cy, top], "quat": list(_Q0),
                       "size": [ped.size, ped.size], "top_z": top}

    bn = geo.bin
    bx, by = bn.centre
    b["bin"] = _compound(client, _open_box(bn.inner_size, bn.wall_height, bn.wall_thickness,
                                           bn.floor_z), BIN_RGBA, (bx, by, 0))
    L["bin"] = {"center": [bx, by, bn.floor_z], "inner_size": [bn.inner_size, bn.inner_size],
                "wall_height": bn.wall_height, "floor_z": bn.floor_z, "wall": bn.wall_thickness}

    b["grid_base"], b["grid"], L["grid"] = _grid_tray(client, geo.grid)
    b["hole_plate"], L["holes"], pipes = _hole_plate(client, geo.holes)
    for i, body in enumerate(pipes):
        b[f"pipe_{i}"] = body
    b["checkerboard"], L["checkerboard"] = _checkerboard(client, geo.board)
    st.layout = L
    logger.debug("built %d station bodies (pellet d=%.3f, %d holes)", len(b), cfg.pellet.diameter,
                 geo.holes.count)
    return st


def _grid_tray(client: int, g: GridTray) -> tuple[int, int, dict[str, Any]]:
    """A dark base plate (first id) with light ribs (second) forming rows x cols pockets."""
    (gx, gy), (ex, ey), rib = g.centre, g.size, g.rib
    zr = g.base + g.pocket_depth / 2
    base = _compound(client, [((ex / 2, ey / 2, g.base / 2), (0, 0, g.base / 2), _Q0)],
                     GRID_FLOOR_RGBA, (gx, gy, 0))
    boxes: list[Box] = []
    for i in range(g.rows + 1):
        y = (i - g.rows / 2) * g.pitch
        boxes.append(((ex / 2, rib / 2, g.pocket_depth / 2), (0, y, zr), _Q0))
    for j in range(g.cols + 1):
        x = (j - g.cols / 2) * g.pitch
        boxes.append(((rib / 2, ey / 2, g.pocket_depth / 2), (x, 0, zr), _Q0))
    ribs = _compound(client, boxes, GRID_RGBA, (gx, gy, 0))
    slots = [[x, y, g.base] for x, y in g.slots]
    return base, ribs, {"center": [gx, gy, g.base], "rows": g.rows, "cols": g.cols,
                        "pitch": g.pitch, "slot_size": g.slot_size,
                        "pocket_depth": g.pocket_depth, "size": [ex, ey], "slots": slots}


def _hole_plate(client: int, h: HolePlate) -> tuple[int, dict[str, Any], list[int]]:
    """A dark plate with rows (along x) of light upright pipes, `layout.hole_cols` per row."""
    (hx, hy), (ex, ey), t = h.centre, h.size, h.thickness
    plate = _compound(client, [((ex / 2, ey / 2, t / 2), (0, 0, t / 2), _Q0)],
                      HOLE_PLATE_RGBA, (hx, hy, 0))
    centres = [list(c) for c in h.openings]
    ring = _pipe(h.inner_diameter / 2, h.pipe_wall, h.pipe_height, t)
    pipes = [_compound(client, ring, PIPE_RGBA, (c[0], c[1], 0)) for c in centres]
    return plate, {"center": [hx, hy, t], "count": h.count, "pitch": h.pitch,
                   "inner_diameter": h.inner_diameter, "pipe_height": h.pipe_height,
                   "bottom_z": t, "outer_diameter": h.outer_diameter, "rows": h.rows,
                   "cols": h.cols, "size": [ex, ey], "holes": centres}, pipes


def _checkerboard(client: int, board: Board) -> tuple[int, dict[str, Any]]:
    """A flat black/white checkerboard: a white slab in the board's frame, black squares on it."""
    nx, ny = board.squares
    sq = board.square
    wx, wy = board.outer  # along board x, y
    top = board.thickness
    x_b, y_b, z_b = np.array(board.x_axis), np.array(board.y_axis), np.array([0, 0, 1.0])
    centre = np.array([board.centre[0], board.centre[1], 0.0])
    yaw = math.atan2(x_b[1], x_b[0])
    white = p.createVisualShape(p.GEOM_BOX, halfExtents=[wx / 2, wy / 2, top / 2],
                                rgbaColor=[0.93, 0.93, 0.93, 1], specularColor=[0, 0, 0],
                                physicsClientId=client)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[wx / 2, wy / 2, top / 2],
                                 physicsClientId=client)
    black = p.createVisualShape(p.GEOM_BOX, halfExtents=[sq / 2, sq / 2, 0.0003],
                                rgbaColor=[0.03, 0.03, 0.03, 1], specularColor=[0, 0, 0],
                                physicsClientId=client)
    links: list[list[float]] = []
    for i in range(nx):
        for j in range(ny):
            if (i + j) % 2 == 0:  # in the board's frame; 0.1 mm proud of the white
                links.append([(i - (nx - 1) / 2) * sq, (j - (ny - 1) / 2) * sq, top / 2 - 0.0002])
    n = len(links)
    body = p.createMultiBody(
        0, col, white, basePosition=[centre[0], centre[1], top / 2],
        baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client,
        linkMasses=[0.0] * n, linkCollisionShapeIndices=[-1] * n,
        linkVisualShapeIndices=[black] * n, linkPositions=links,
        linkOrientations=[[0, 0, 0, 1]] * n, linkInertialFramePositions=[[0, 0, 0]] * n,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * n, linkParentIndices=[0] * n,
        linkJointTypes=[p.JOINT_FIXED] * n, linkJointAxis=[[0, 0, 1]] * n,
    )
    origin = centre + np.array([0, 0, top]) - ((nx - 2) / 2 * x_b + (ny - 2) / 2 * y_b) * sq
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x_b, y_b, z_b, origin
    corners = [(origin + i * sq * x_b + j * sq * y_b).tolist()
               for j in range(ny - 1) for i in range(nx - 1)]
    footprint = [abs(x_b[k]) * wx + abs(y_b[k]) * wy for k in (0, 1)]  # along world x, y
    return body, {"center": centre.tolist(), "T_world_board": T.tolist(), "square_size": sq,
                  "pattern_size": [nx - 1, ny - 1], "squares": [nx, ny], "size": footprint,
                  "corners": corners}
