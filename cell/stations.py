"""The cell's stations as one set of numbers: what the sim builds and the controller acts on.

`[layout]` in the config says where each station stands and what a cell owner may
change (pitches, the hole count, the pipe and pedestal heights); the other dimensions
(rims, walls, plate and base thicknesses) are facts of the stations as built. Both
sides read them here: `sim/stations.py` builds its bodies from these dataclasses (only
colours and mesh detail stay there), and the trees and the perception worker aim at
them, so a wall height or a pipe top has one home and cannot drift between the two.
All lengths in m, in the world frame (origin at the pick-area centre on the table top).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cell.config import CellConfig

XY = tuple[float, float]
XYZ = tuple[float, float, float]

TRAY_RIM_HEIGHT = 0.012
TRAY_RIM_THICKNESS = 0.008
# side of the square change-over pedestal: a laid-down pellet fits with margin, and the
# wrist camera under a horizontal tool (77 mm behind the TCP) passes beside it
PEDESTAL_SIZE = 0.06
BIN_INNER = 0.14  # inner side of the square bin
BIN_WALL_HEIGHT = 0.08  # the walls stand on the table: this is their top z
BIN_WALL = 0.006
BIN_FLOOR = 0.004
GRID_BASE = 0.004  # the base plate under the pockets: its top is the pocket floor
GRID_POCKET_DEPTH = 0.008  # the ribs between pockets stand this high on the base
GRID_SLOT_CLEARANCE = 0.006  # pocket side = pellet diameter + this (ribs at least 4 mm)
GRID_MIN_RIB = 0.004
HOLE_PLATE_THICKNESS = 0.01
HOLE_PLATE_DEPTH = 0.08  # least plate side across the rows
HOLE_PLATE_MARGIN = 0.03  # plate beyond the outer rows' pitch, across the rows
PIPE_WALL = 0.003
BOARD_BORDER = 0.01  # white beyond the outer squares: the corner finder needs a quiet zone


@dataclass(frozen=True)
class Tray:
    """The square pick-area tray: a low rim on the table around the origin."""

    size: float  # inner side
    rim_height: float
    rim_thickness: float


@dataclass(frozen=True)
class Pedestal:
    """The change-over pedestal: a square block the pellet is set down on."""

    centre: XY
    size: float
    top_z: float


@dataclass(frozen=True)
class Bin:
    """The open bin: a floor and four walls standing on the table."""

    centre: XY
    inner_size: float
    wall_height: float  # also the walls' top z
    wall_thickness: float
    floor_z: float  # top of the floor (its thickness)


@dataclass(frozen=True)
class GridTray:
    """The grid tray: a base plate with ribs forming rows × cols pockets, row-major."""

    centre: XY
    rows: int
    cols: int
    pitch: float
    base: float  # base thickness: the pocket floor's z
    pocket_depth: float  # rib height above the base
    slot_clearance: float
    slot_size: float  # pocket side
    size: XY  # outer extent along x and y

    @property
    def rib(self) -> float:
        """Thickness of the ribs between pockets."""
        return self.pitch - self.slot_size

    def slot_xy(self, index: int) -> XY:
        """Centre of pocket `index` (row-major; rows along y, columns along x)."""
        r, c = divmod(index, self.cols)
        return (self.centre[0] + (c - (self.cols - 1) / 2) * self.pitch,
                self.centre[1] + (r - (self.rows - 1) / 2) * self.pitch)

    @property
    def slots(self) -> tuple[XY, ...]:
        """Every pocket centre, row-major."""
        return tuple(self.slot_xy(i) for i in range(self.rows * self.cols))


@dataclass(frozen=True)
class HolePlate:
    """The hole plate: a dark plate with rows (along x) of upright pipes, `cols` per row."""

    centre: XY
    count: int
    cols: int
    rows: int
    pitch: float
    thickness: float  # the pipes stand on the plate: this is their bottom z
    pipe_height: float
    pipe_wall: float
    clearance: float
    inner_diameter: float
    size: XY  # plate extent along x and y

    @property
    def depth(self) -> float:
        """Plate side across the rows (along y)."""
        return self.size[1]

    @property
    def outer_diameter(self) -> float:
        """Outer diameter of a pipe."""
        return self.inner_diameter + 2 * self.pipe_wall

    @property
    def top_z(self) -> float:
        """Height of the pipe openings: the plate plus a pipe."""
        return self.thickness + self.pipe_height

    @property
    def openings(self) -> tuple[XYZ, ...]:
        """Centres of the pipe openings, row by row (the order the station is built in)."""
        return tuple(
            (self.centre[0] + (k % self.cols - (self.cols - 1) / 2) * self.pitch,
             self.centre[1] + (k // self.cols - (self.rows - 1) / 2) * self.pitch, self.top_z)
            for k in range(self.count))


@dataclass(frozen=True)
class Board:
    """The calibration checkerboard lying flat on the table: the sim builds it, the cell aims at it.

    Its frame: origin at the centre of the top face, x along the columns of inner corners,
    z up, y completing a right-handed frame.
    """

    centre: XYZ  # centre of the top face
    x_axis: XYZ
    y_axis: XYZ
    pattern: tuple[int, int]  # inner corners (cols, rows)
    square: float  # side of a square
    thickness: float  # the top face's z
    border: float  # white beyond the outer squares

    @property
    def squares(self) -> tuple[int, int]:
        """Squares along x and y: one more than the inner corners."""
        return self.pattern[0] + 1, self.pattern[1] + 1

    @property
    def outer(self) -> XY:
        """Size of the board along its x and y, border included."""
        nx, ny = self.squares
        return nx * self.square + 2 * self.border, ny * self.square + 2 * self.border

    @property
    def corners(self) -> tuple[XYZ, ...]:
        """The inner corners in the world, row by row along x, the rows stepping along -y.

        That is the order OpenCV reports them in for one of the board's two symmetric
        readings; calibration resolves which one a view shows.
        """
        cols, rows = self.pattern
        ex, ey = self.x_axis, tuple(-v for v in self.y_axis)
        o = [c - ((cols - 1) / 2 * x + (rows - 1) / 2 * y) * self.square
             for c, x, y in zip(self.centre, ex, ey, strict=True)]
        return tuple(
            (o[0] + (i * ex[0] + j * ey[0]) * self.square,
             o[1] + (i * ex[1] + j * ey[1]) * self.square,
             o[2] + (i * ex[2] + j * ey[2]) * self.square)
            for j in range(rows) for i in range(cols))


@dataclass(frozen=True)
class Stations:
    """Every station of the cell."""

    tray: Tray
    pedestal: Pedestal
    bin: Bin
    grid: GridTray
    holes: HolePlate
    board: Board

    @classmethod
    def from_config(cls, cfg: CellConfig) -> Stations:
        """The stations of the configured cell."""
        lay = cfg.layout
        return cls(
            tray=Tray(lay.pick_area_size, TRAY_RIM_HEIGHT, TRAY_RIM_THICKNESS),
            pedestal=Pedestal(_xy(lay.changeover), PEDESTAL_SIZE, lay.changeover_height),
            bin=Bin(_xy(lay.bin), BIN_INNER, BIN_WALL_HEIGHT, BIN_WALL, BIN_FLOOR),
            grid=grid_tray(cfg),
            holes=hole_plate(cfg),
            board=board(cfg),
        )


def _xy(v: list[float]) -> XY:
    return (float(v[0]), float(v[1]))


def grid_tray(cfg: CellConfig) -> GridTray:
    """The grid tray of the configured cell (rows × cols from `placement.grid`)."""
    rows, cols, pitch = cfg.placement.grid.rows, cfg.placement.grid.cols, cfg.layout.grid_pitch
    slot = min(cfg.pellet.diameter + GRID_SLOT_CLEARANCE, pitch - GRID_MIN_RIB)
    rib = pitch - slot
    return GridTray(
        centre=_xy(cfg.layout.grid), rows=rows, cols=cols, pitch=pitch, base=GRID_BASE,
        pocket_depth=GRID_POCKET_DEPTH, slot_clearance=GRID_SLOT_CLEARANCE, slot_size=slot,
        size=(cols * pitch + rib, rows * pitch + rib),
    )


def hole_plate(cfg: CellConfig) -> HolePlate:
    """The hole plate of the configured cell."""
    lay = cfg.layout
    n, pitch = lay.hole_count, lay.hole_pitch
    cols = min(lay.hole_cols, n)
    rows = math.ceil(n / cols)
    return HolePlate(
        centre=_xy(lay.holes), count=n, cols=cols, rows=rows, pitch=pitch,
        thickness=HOLE_PLATE_THICKNESS, pipe_height=lay.pipe_height,
        pipe_wall=PIPE_WALL, clearance=lay.hole_clearance,
        inner_diameter=cfg.pellet.diameter + lay.hole_clearance,
        size=(cols * pitch, max(HOLE_PLATE_DEPTH, rows * pitch + HOLE_PLATE_MARGIN)),
    )


def board(cfg: CellConfig) -> Board:
    """The calibration board of the configured cell: `perception.board` at `layout.checkerboard`."""
    b = cfg.perception.board
    yaw = math.radians(b.yaw_deg)
    x, y = cfg.layout.checkerboard
    return Board(
        centre=(float(x), float(y), b.thickness),
        x_axis=(math.cos(yaw), math.sin(yaw), 0.0),
        y_axis=(-math.sin(yaw), math.cos(yaw), 0.0),
        pattern=(b.cols, b.rows), square=b.square, thickness=b.thickness, border=BOARD_BORDER,
    )
