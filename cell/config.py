"""Cell configuration: one TOML file, validated at start, with errors that name the field."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec7 = Annotated[list[float], Field(min_length=7, max_length=7)]
XY = Annotated[list[float], Field(min_length=2, max_length=2)]
PosFloat = Annotated[float, Field(gt=0)]


class ConfigError(ValueError):
    """Invalid configuration; `field` names the offending key (dotted)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.message = message


def finite(value: Any) -> Any:
    """A pydantic field check: NaN and infinity (also inside lists) are refused."""
    values = value if isinstance(value, list) else [value]
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError("must be a finite number")
    return value


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @field_validator("*", mode="after")
    @classmethod
    def _finite(cls, value: Any) -> Any:
        """Reject NaN and infinity anywhere in the config."""
        return finite(value)


CellId = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")]


class CellSection(_Model):
    id: CellId = "demo"


class PelletSection(_Model):
    diameter: PosFloat = 0.020
    length: PosFloat = 0.040
    mass: PosFloat = 0.015
    # the parts' size tolerance (relative): the cell takes a grasp wider than the
    # diameter this much over for one that caught a second pellet (sim.size_spread <= it)
    tolerance: Annotated[float, Field(ge=0, le=0.2)] = 0.05


class BusSecurity(_Model):
    config_file: str | None = None  # a zenoh JSON5 file merged over the generated config


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")
PORTED = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(value: str) -> str:
    """A Zenoh endpoint `protocol/address` (`host:port` with a port 0–65535 where it has one)."""
    proto, sep, address = value.partition("/")
    if not sep or proto not in ENDPOINT_PROTOCOLS or not address:
        raise ValueError(f"{value!r} is not an endpoint like 'tcp/127.0.0.1:7447' "
                         f"(protocols: {', '.join(ENDPOINT_PROTOCOLS)})")
    if proto in PORTED:
        host, colon, port = address.split("#", 1)[0].rpartition(":")
        if not colon or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"{value!r}: expected {proto}/HOST:PORT with a port 0-65535")
    return value


def _one_or_many(value: Any) -> Any:
    """A single endpoint given as a plain string is a list of one."""
    return [value] if isinstance(value, str) else value


Endpoints = Annotated[list[Annotated[str, AfterValidator(check_endpoint)]],
                      BeforeValidator(_one_or_many)]


class BusSection(_Model):
    mode: Literal["peer", "client"] = "peer"
    listen: Endpoints = ["tcp/127.0.0.1:7447"]
    connect: Endpoints = []
    # where the other peers listen so that gossip can mesh them (port 0: any free port)
    peer_listen: Endpoints = ["tcp/127.0.0.1:0"]
    multicast_scouting: bool = False
    security: BusSecurity = BusSecurity()
    # mutual TLS and access control by role (`cell certs DIR`); None: the bus is open
    tls_dir: str | None = None


class StateMix(_Model):
    standing: Annotated[float, Field(ge=0)] = 0.3
    sleeping: Annotated[float, Field(ge=0)] = 0.45
    slant: Annotated[float, Field(ge=0)] = 0.25

    @model_validator(mode="after")
    def _some(self) -> StateMix:
        if self.standing + self.sleeping + self.slant <= 0:
            raise ValueError("at least one state needs a positive weight")
        return self


class Lighting(_Model):
    shadows: bool = True
    light_azimuth_deg: Annotated[list[float], Field(min_length=2, max_length=2)] = [-180.0, 180.0]
    light_elevation_deg: Annotated[list[float], Field(min_length=2, max_length=2)] = [35.0, 55.0]
    shadow_strength: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.45, 0.7]
    ambient: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.35, 0.5]
    unevenness: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.2, 0.45]
    noise_std: Annotated[float, Field(ge=0)] = 2.0


class LayoutSection(_Model):
    """The cell's stations on the table: centres (x, y) in the world frame and their sizes.

    A real cell has the same stations as the simulated one; the sim builds them from here
    and the controller acts on them (`cell/stations.py` derives the full geometry).
    """

    robot_base: XY = [-0.55, 0.0]
    pick_area_size: PosFloat = 0.26  # side of the square pick-area tray, centred on the origin
    changeover: XY = [-0.20, 0.30]  # centre of the change-over pedestal
    bin: XY = [0.05, 0.33]  # centre of the bin
    grid: XY = [-0.16, -0.31]  # centre of the grid tray (rows x cols: placement.grid)
    holes: XY = [0.08, -0.31]  # centre of the hole plate (its pipe count: hole_count)
    # between the robot base and the tray: a camera above it stays within reach
    checkerboard: XY = [-0.31, 0.0]
    grid_pitch: PosFloat = 0.045  # m between neighbouring grid pockets
    # 3 rows of 4 pipes: the default scene's 10 pellets fit, like the 3 x 4 grid tray
    hole_count: Annotated[int, Field(ge=1, le=24)] = 12  # pipes on the hole plate
    hole_cols: Annotated[int, Field(ge=1, le=12)] = 4  # pipes per row; more holes, more rows
    hole_pitch: PosFloat = 0.05  # m between neighbouring pipes
    hole_clearance: PosFloat = 0.002  # pipe inner diameter = pellet diameter + this
    pipe_height: PosFloat = 0.03  # pipes stand this high on the plate
    # a pedestal: the tool turns horizontal above it, the wrist camera below the tool stays
    # clear of the table (at 0.06 the camera and the forearm hit the table and the tray)
    changeover_height: PosFloat = 0.10

    @field_validator("holes", mode="before")
    @classmethod
    def _centre_not_count(cls, value: Any) -> Any:
        """A count given for the plate centre (as `sim.holes` was) says where the count lives."""
        if isinstance(value, int):
            raise ValueError("is the hole plate's centre [x, y]; the pipe count is "
                             "layout.hole_count")
        return value


class SimSection(_Model):
    seed: Annotated[int, Field(ge=0)] = 0
    pellets: Annotated[int, Field(ge=0, le=80)] = 10
    mix: StateMix = StateMix()
    cluster_fraction: Annotated[float, Field(ge=0, le=1)] = 0.4
    size_spread: Annotated[float, Field(ge=0, le=0.2)] = 0.02
    # a pellet that finds no free spot in a crowded tray: false drops it from above (it may
    # land on others: a second layer), true slides it against a pellet already there (a
    # single layer, touching); the dense bench's trays (`cell bench --dense`) set it
    single_layer: bool = False
    lighting: Lighting = Lighting()
    real_time_factor: Annotated[float, Field(ge=0)] = 0.0  # 0: as fast as possible
    # between actions: "wall" keeps physics stepping in step with the wall clock (the arm
    # holding), so that perception, planning and the bus count in every cycle as on a real
    # cell; "frozen" stops the clock until the next action (for debugging: a cycle time
    # measured on it leaves out everything but the arm and the gripper)
    idle_clock: Literal["wall", "frozen"] = "wall"
    physics_hz: Annotated[int, Field(ge=120, le=2000)] = 240
    gui: bool = False
    # the world snapshot the sim writes as it runs and a restarted sim comes back to
    # (`sim/snapshot.py`); none: every start is a fresh seeded scene (`cell run` sets it)
    state_path: str | None = None


class WorkspaceBox(_Model):
    min: Vec3 = [-0.45, -0.6, -0.005]
    max: Vec3 = [0.6, 0.6, 0.9]

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceBox:
        if any(lo >= hi for lo, hi in zip(self.min, self.max, strict=True)):
            raise ValueError("workspace min must be below max on every axis")
        return self


class RobotSection(_Model):
    # LBR iiwa 14 R820 joint speed limits (85, 85, 100, 75, 130, 135, 135 deg/s).
    max_velocity: Vec7 = [1.48, 1.48, 1.74, 1.30, 2.26, 2.35, 2.35]
    max_acceleration: Vec7 = [8.0, 8.0, 8.0, 8.0, 10.0, 10.0, 10.0]
    max_jerk: Vec7 = [80.0, 80.0, 80.0, 80.0, 100.0, 100.0, 100.0]
    # Linear (Cartesian) motion limits of the tool centre point.
    max_linear_velocity: PosFloat = 0.5
    max_linear_acceleration: PosFloat = 2.0
    max_linear_jerk: PosFloat = 20.0
    # Orientation limits of linear moves (rotation about the slerp axis).
    max_angular_velocity: PosFloat = 1.5
    max_angular_acceleration: PosFloat = 6.0
    max_angular_jerk: PosFloat = 60.0
    # Joint position limits (LBR iiwa: +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg).
    min_position: Vec7 = [-2.967, -2.094, -2.967, -2.094, -2.967, -2.094, -3.054]
    max_position: Vec7 = [2.967, 2.094, 2.967, 2.094, 2.967, 2.094, 3.054]
    # The TCP box; min z 8 mm keeps the fingertips (8 mm below the TCP) off the table.
    workspace: WorkspaceBox = WorkspaceBox(min=[-0.45, -0.6, 0.008], max=[0.6, 0.6, 0.9])
    home: Vec7 = [0.0, 0.35, 0.0, -1.6, 0.0, 1.2, 0.0]
    # Flange -> TCP along the tool axis (flange z): the TCP sits between the finger pads.
    tcp_offset: PosFloat = 0.112
    gripper_max_width: PosFloat = 0.085
    gripper_default_force: PosFloat = 30.0
    gripper_max_force: PosFloat = 80.0
    gripper_speed: PosFloat = 0.15  # m/s of each finger while closing or opening
    gripper_timeout: PosFloat = 1.0  # s of sim time before a gripper command gives up
    gripper_holding_width: PosFloat = 0.003  # closed on something when wider than this
    settle_tolerance: PosFloat = 2e-4  # rad: a move ends when every joint is this close
    self_collision_margin: Annotated[float, Field(ge=0)] = 0.002
    state_rate_hz: Annotated[float, Field(ge=20)] = 50.0

    @field_validator("max_velocity", "max_acceleration", "max_jerk")
    @classmethod
    def _positive(cls, value: list[float]) -> list[float]:
        if any(v <= 0 for v in value):
            raise ValueError("every joint limit must be positive")
        return value

    @model_validator(mode="after")
    def _position_limits(self) -> RobotSection:
        if any(lo >= hi for lo, hi in zip(self.min_position, self.max_position, strict=True)):
            raise ValueError("min_position must be below max_position on every joint")
        if any(
            not lo <= q <= hi
            for lo, q, hi in zip(self.min_position, self.home, self.max_position, strict=True)
        ):
            raise ValueError("home must be inside the joint position limits")
        return self


class CameraSection(_Model):
    width: Annotated[int, Field(ge=64, le=4096)] = 640
    height: Annotated[int, Field(ge=48, le=4096)] = 480
    fov_deg: Annotated[float, Field(gt=10, lt=120)] = 50.0
    near: PosFloat = 0.02
    far: PosFloat = 3.0
    # True mount of the camera on the flange (sim only; perception must calibrate it).
    # Camera eye 0.077 m behind the TCP, to the side: the gripper stays out of view.
    mount_xyz: Vec3 = [-0.075, 0.0, 0.035]
    mount_rpy: Vec3 = [0.0, 0.03, 1.5708]
    capture_height: PosFloat = 0.40
    # m along +x from the pick view to the side view, the second look that confirms a
    # clustered pellet before its pick (`tree.confirm_clustered`); as far along +y to the
    # second side view (`tree.side_looks`)
    side_view_offset: Annotated[float, Field(gt=0, le=0.1)] = 0.03
    # sim only: render at supersample x the size and area-average down (anti-aliasing)
    supersample: Annotated[int, Field(ge=1, le=4)] = 2
    # sim only, on the wall clock: the sim time a capture takes (exposure and read-out of a
    # 30 fps camera); the renderer's own time is the simulator's cost, not the cell's
    frame_time_s: Annotated[float, Field(ge=0, le=1)] = 0.033
    # a capture that waited this long in the driver's queue is refused (`busy`), not
    # rendered: its requester has given up (the controller waits 10 s for a frame)
    max_wait_s: PosFloat = 10.0


class CameraDriverSection(_Model):
    """`cell camera`: what is asked of a real camera, and where a fixed one is mounted.

    Resolution, frame rate, exposure and gain are asked of a device or stream (a video file
    or a photo folder is served as it is); the driver logs what the backend actually did.
    """

    width: Annotated[int, Field(ge=16, le=8192)] | None = None  # none: the camera's own
    height: Annotated[int, Field(ge=16, le=8192)] | None = None
    fps: PosFloat | None = None
    exposure: float | None = None  # in the backend's units (V4L2: 100 us); none: auto
    gain: Annotated[float, Field(ge=0)] | None = None
    # --fixed-mount: the pose [x, y, z, qx, qy, qz, qw] of the camera's mount in the world,
    # sent as every frame's T_world_flange (a fixed camera calibrated with T_flange_camera
    # the identity gives its own pose here)
    fixed_pose: Vec7 | None = None
    retry_s: PosFloat = 1.0  # between attempts to open a lost camera again
    frame_timeout_s: PosFloat = 2.0  # a device or stream silent this long is lost

    @model_validator(mode="after")
    def _checked(self) -> CameraDriverSection:
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height, or neither")
        if self.fixed_pose is not None:
            norm = math.sqrt(sum(v * v for v in self.fixed_pose[3:]))
            if abs(norm - 1.0) > 1e-6:
                raise ValueError(f"fixed_pose: its quaternion must be unit length "
                                 f"(norm {norm:.6f})")
        return self


class BoardSection(_Model):
    """The calibration checkerboard (inner corners), lying flat at `layout.checkerboard`."""

    cols: Annotated[int, Field(ge=3)] = 8
    rows: Annotated[int, Field(ge=3)] = 6
    square: PosFloat = 0.015
    thickness: Annotated[float, Field(ge=0)] = 0.002
    yaw_deg: float = 90.0  # direction of the board's x axis (along cols) about world +z


class PerceptionSection(_Model):
    segmentation: Literal["nayar", "otsu"] = "nayar"
    isolated: Literal["pca_svr", "svd"] = "pca_svr"
    # touching pellets: Algorithm 2 (hypothesise and verify) or the silhouette fit
    cluster: Literal["heuristic", "fit"] = "heuristic"
    model_path: str | None = None
    calibration_path: str | None = None
    # `cell run` starts this many (0: the workers run elsewhere, a shared pool)
    workers: Annotated[int, Field(ge=0, le=8)] = 1
    # the cells a `cell perception` worker serves (none: cell.id); a pool serves several
    cells: list[CellId] = []
    # a request a worker leaves unanswered this long is sent to another worker
    request_timeout_s: Annotated[float, Field(gt=0, le=60)] = 5.0
    board: BoardSection = BoardSection()
    overlay_dir: str | None = None  # where overlays asked for with "save_overlay" are written


class BinPlacement(_Model):
    drop_height: PosFloat = 0.15
    # a dropped pellet lands as it falls: by default it is dropped as it was picked; true
    # stands lying pellets up at the change-over first (the paper's way)
    upright: bool = False


class GridPlacement(_Model):
    rows: Annotated[int, Field(ge=1, le=10)] = 3
    cols: Annotated[int, Field(ge=1, le=10)] = 4


class HolePlacement(_Model):
    approach_height: PosFloat = 0.05


class PlacementSection(_Model):
    mode: Literal["bin", "grid", "hole"] = "bin"
    # "package.module:factory" building a subtree of your own
    custom: Annotated[str, Field(pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")] | None = None
    bin: BinPlacement = BinPlacement()
    grid: GridPlacement = GridPlacement()
    hole: HolePlacement = HolePlacement()


class PlanningSection(_Model):
    """Gripper footprint and margins of Algorithm 3 (cell/planning)."""

    finger_depth: PosFloat = 0.016  # along the non-closing direction (pellet axis)
    finger_width: PosFloat = 0.011  # finger + pad, along the closing direction
    grasp_clearance: Annotated[float, Field(ge=0)] = 0.008  # open span = diameter + 2 x this
    end_gap: Annotated[float, Field(ge=0)] = 0.004  # sections 1/3 start this far past the ends
    safety_margin: Annotated[float, Field(ge=0)] = 0.002  # obstacles nearer than this collide
    push_height: PosFloat = 0.012  # TCP z while travelling a path (fingertips 4 mm up)
    min_grasp_z: PosFloat = 0.010  # lowest TCP z of a grasp
    standing_yaw_step_deg: Annotated[float, Field(gt=0, le=90)] = 15.0
    score_step: Annotated[float, Field(gt=0, le=1)] = 0.1  # scores this close rank equal
    # a sleeping pellet whose long sides have no room for the fingers (along the rim, between
    # two others) is gripped by its end faces, the fingers closing along its axis
    end_grip: bool = True


class TreeSection(_Model):
    tick_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    # direction the tool points (about +z) while it stands a pellet up on the pedestal
    changeover_tool_yaw_deg: float = 330.0
    retries: Annotated[int, Field(ge=0, le=10)] = 3
    timeout_s: PosFloat = 30.0
    # sweeps of a pellet's hurdles followed by a fresh look before its pick; after that
    # (and with 0 from the start: the paper's way) the sweep and the pick are one motion;
    # a slant pellet (it leans on others) always gets at least one look after a push
    looks_after_push: Annotated[int, Field(ge=0, le=5)] = 0
    # picks one look serves while they touch no other pellet (trees/look.py); 1: a look
    # before every pick (the paper's way)
    picks_per_look: Annotated[int, Field(ge=1, le=10)] = 5
    # a pellet in a cluster is picked once two views agree on it (the pick view and the
    # side view): when the next pick's target has not been seen alike from both, the
    # cell looks from the side first and plans again (trees/look.py)
    confirm_clustered: bool = True
    # looks from the side a doubtful target may get in one cycle: the side view (along +x
    # of the pick view), then the second side view (along +y), which decides where the
    # first two disagreed
    side_looks: Annotated[int, Field(ge=1, le=2)] = 2


class CellConfig(_Model):
    """The whole configuration of one cell."""

    cell: CellSection = CellSection()
    pellet: PelletSection = PelletSection()
    bus: BusSection = BusSection()
    sim: SimSection = SimSection()
    layout: LayoutSection = LayoutSection()
    robot: RobotSection = RobotSection()
    camera: CameraSection = CameraSection()
    camera_driver: CameraDriverSection = CameraDriverSection()
    perception: PerceptionSection = PerceptionSection()
    placement: PlacementSection = PlacementSection()
    planning: PlanningSection = PlanningSection()
    tree: TreeSection = TreeSection()


def _parse_value(text: str) -> Any:
    """Parse a `--set` value as a TOML value, falling back to a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_set(data: dict[str, Any], assignment: str) -> None:
    """Apply one `key.path=value` assignment to a nested dict in place."""
    key, sep, value = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(key or assignment, "expected key=value")
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(key, f"'{part}' is not a table")
        node = child
    node[parts[-1]] = _parse_value(value.strip())


def default_toml() -> str:
    """The packaged default configuration file's text."""
    return resources.files("cell").joinpath("default.toml").read_text()


def load_config(path: str | Path | None = None, sets: Iterable[str] = ()) -> CellConfig:
    """Load the packaged default, merge FILE over it, apply `--set`s and validate."""
    data = tomllib.loads(default_toml())
    if path is not None:
        try:
            override = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError("--config", f"no such file: {path}") from exc
        except IsADirectoryError as exc:
            raise ConfigError("--config", f"{path} is a directory, not a TOML file") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError("--config", f"{path} is not UTF-8 text ({exc.reason} at byte "
                              f"{exc.start})") from exc
        except OSError as exc:
            raise ConfigError("--config", f"cannot read {path}: {exc.strerror}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("--config", f"{path} is not valid TOML: {exc}") from exc
        _merge(data, override)
    for assignment in sets:
        apply_set(data, assignment)
    return validate_config(data)


# keys that left their section: old dotted path -> new one (an old key is an error naming both)
MOVED: dict[str, str] = {
    **{f"sim.layout.{k}": f"layout.{k}" for k in (
        "robot_base", "pick_area_size", "changeover", "bin", "grid", "holes", "checkerboard")},
    "sim.layout": "layout",  # after its keys: an old key inside it is named exactly
    "sim.grid_pitch": "layout.grid_pitch",
    "sim.holes": "layout.hole_count",
    "sim.hole_cols": "layout.hole_cols",
    "sim.hole_pitch": "layout.hole_pitch",
    "sim.hole_clearance": "layout.hole_clearance",
    "sim.pipe_height": "layout.pipe_height",
    "sim.changeover_height": "layout.changeover_height",
}
# keys that are derived now: old dotted path -> what it is derived from
DERIVED: dict[str, str] = {
    "perception.hole_top_z": "the hole plate's thickness + layout.pipe_height (cell/stations.py)",
}


def _lookup(data: dict[str, Any], dotted: str) -> Any:
    """The value at a dotted path of a nested dict, or None."""
    node: Any = data
    for part in dotted.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def _check_moved(data: dict[str, Any]) -> None:
    """Refuse a key that moved (naming where it lives now) or that is derived now."""
    for old, new in MOVED.items():
        if _lookup(data, old) is not None:
            raise ConfigError(old, f"moved to {new}")
    for old, source in DERIVED.items():
        if _lookup(data, old) is not None:
            raise ConfigError(old, f"is no longer set: it is derived from {source}")


def validate_config(data: dict[str, Any]) -> CellConfig:
    """Validate a nested dict; raise ConfigError naming the first bad field."""
    _check_moved(data)
    try:
        cfg = CellConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"])
        raise ConfigError(field, err["msg"]) from exc
    if cfg.sim.size_spread > cfg.pellet.tolerance:
        raise ConfigError("sim.size_spread", f"{cfg.sim.size_spread} is over the parts' "
                          f"tolerance pellet.tolerance = {cfg.pellet.tolerance}: the "
                          "cell would take the larger pellets for two in the fingers")
    return cfg


def _merge(base: dict[str, Any], over: dict[str, Any]) -> None:
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value
