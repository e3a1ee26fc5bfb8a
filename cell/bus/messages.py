"""Message models of bus contract v1; requests are validated here, errors name the field."""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cell.bus.codec import BusError, decode_object, encode
from cell.config import finite

Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[float], Field(min_length=4, max_length=4)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
Vec7 = Annotated[list[float], Field(min_length=7, max_length=7)]
Mat16 = Annotated[list[float], Field(min_length=16, max_length=16)]


class Message(BaseModel):
    """Base of every bus message: unknown fields are refused, numbers must be finite."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("*", mode="after")
    @classmethod
    def _finite(cls, value: Any) -> Any:
        return finite(value)


class Reply(Message):
    """Field common to every reply."""

    model_config = ConfigDict(extra="allow")
    ok: bool


class ErrorBody(Message):
    code: str
    message: str


class ErrorReply(Message):
    """What every request that cannot be honoured gets; nothing is changed."""

    ok: Literal[False] = False
    error: ErrorBody


class MoveStep(Message):
    """One target of a motion: joints, or a TCP pose reached by a joint move or a line."""

    joints: Vec7 | None = None
    pose: Vec7 | None = Field(None, description="TCP target [x, y, z, qx, qy, qz, qw] (world)")
    linear: bool = Field(False, description="straight-line Cartesian path (pose targets only)")
    speed: Annotated[float, Field(gt=0, le=1)] = 1.0
    free_yaw: bool = Field(
        False, description="the tool may turn about its own axis: the nearest reachable yaw is used"
    )
    near_home: bool = Field(
        False, description="a joint move to the solution nearest home, not the current joints"
    )

    @model_validator(mode="after")
    def _one_target(self) -> MoveStep:
        if (self.joints is None) == (self.pose is None):
            raise ValueError("give exactly one of 'joints' or 'pose'")
        if (self.linear or self.free_yaw or self.near_home) and self.pose is None:
            raise ValueError("'linear' needs a 'pose' target")
        if self.linear and self.near_home:
            raise ValueError("'near_home' is for joint moves, not 'linear' ones")
        if self.pose is not None:
            norm = math.sqrt(sum(v * v for v in self.pose[3:]))
            if abs(norm - 1.0) > 1e-3:
                raise ValueError(f"pose quaternion must be unit length (norm {norm:.4f})")
        return self


MAX_THEN = 8  # further targets one robot/move may carry


class MoveRequest(MoveStep):
    """`robot/move`: a joint target or a TCP pose target; the reply comes when the motion ends.

    `then` adds further targets to the same motion: the arm passes through each target
    before the last without stopping, the next segment starting while the one before
    slows down (as far as the joint limits allow, and at most over half of either
    segment, so a straight line's second half stays on its line).
    """

    record: bool = Field(False, description="reply with the commanded trajectory samples")
    then: Annotated[list[MoveStep], Field(max_length=MAX_THEN)] = Field(
        default_factory=list,
        description="further targets of the same motion, blended: no stop in between",
    )
    stop_force: Annotated[float, Field(gt=0, le=200)] | None = Field(
        None, description="a guarded motion: stop where the force on the tool (N) exceeds this",
    )


class GripperRequest(Message):
    """`robot/gripper`: open (to a width, default fully), or close with a force in newtons."""

    command: Literal["open", "close"]
    force: Annotated[float, Field(gt=0)] | None = None
    width: Annotated[float, Field(gt=0)] | None = Field(
        None, description="open only: finger opening in m (default robot.gripper_max_width)"
    )

    @model_validator(mode="after")
    def _width_for_open(self) -> GripperRequest:
        if self.width is not None and self.command != "open":
            raise ValueError("'width' goes with command 'open'")
        return self


class EstopMessage(Message):
    """`robot/estop`: engage brakes the arm at once; motion is refused until release."""

    engaged: bool
    reason: str | None = None


class ResetRequest(Message):
    """`sim/reset`: rebuild the scene from a seed."""

    seed: Annotated[int, Field(ge=0)]
    pellets: Annotated[int, Field(ge=0, le=80)] | None = None


class GripperState(Message):
    width: float
    holding: bool


class RobotState(Message):
    """`robot/state`: measured joint state, TCP pose, gripper and mode."""

    stamp: float
    q: Vec7
    qd: Vec7
    tcp: Vec7
    gripper: GripperState
    mode: Literal["idle", "moving", "estop", "fault"]
    tcp_wrench: Vec6 | None = Field(
        None, description="external wrench on the tool from the joint torques: force (N) and "
                          "moment (N m) at the TCP, world frame",
    )


class Contact(Message):
    """Where a guarded motion (`stop_force`) stopped: the wrench that tripped it, the TCP."""

    wrench: Vec6
    tcp: Vec7


class MoveReply(Message):
    ok: Literal[True] = True
    duration: float
    min_duration: float | None = None  # s: the same motion at full speed (Ruckig minimum time)
    state: RobotState
    trajectory: dict[str, list[Any]] | None = None
    contact: Contact | None = None  # a guarded motion that stopped on contact


class GripperReply(Message):
    ok: Literal[True] = True
    width: float
    holding: bool


class FrameHeader(Message):
    """Attachment of every frame: the flange pose from forward kinematics, not the camera's."""

    model_config = ConfigDict(extra="allow")
    frame_id: int
    stamp: float
    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]
    encoding: Literal["rgb8"] = "rgb8"
    T_world_flange: Mat16


def frame_message(
    rgb: np.ndarray, frame_id: int, stamp: float, T_world_flange: np.ndarray
) -> tuple[bytes, bytes]:
    """A frame as `camera/capture` and `camera/image` carry it: (rgb8 pixels, FrameHeader JSON).

    Every camera, simulated or real, builds its replies here, so the wire format has one
    home: the raw H x W x 3 bytes, row-major, and the validated header as attachment.
    """
    pixels = np.ascontiguousarray(rgb, dtype=np.uint8)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise ValueError(f"an rgb8 frame is H x W x 3, got shape {pixels.shape}")
    header = FrameHeader(
        frame_id=frame_id,
        stamp=stamp,
        width=pixels.shape[1],
        height=pixels.shape[0],
        encoding="rgb8",
        T_world_flange=np.asarray(T_world_flange, dtype=float).reshape(-1).tolist(),
    )
    return pixels.tobytes(), encode(header.model_dump())


PelletState = Literal["standing", "sleeping", "slant"]


class Pellet(Message):
    """One pellet of a Detections message, in the world frame."""

    model_config = ConfigDict(extra="allow")
    state: PelletState
    pixel: Vec2
    position: Vec3
    yaw: float | None = Field(None, description="axis about +z, [0, pi); null: standing")
    inclination: float = Field(0.0, description="axis above the table: 0 sleeping, pi/2 standing")
    in_cluster: bool = False
    method: str = ""
    score: float = 1.0
    rise_yaw: float | None = Field(None, description="slant only: direction the axis rises")


class Detections(Message):
    """`perception/detect` and `perception/pose` reply: the pellets one frame shows."""

    model_config = ConfigDict(extra="allow")
    frame_id: int
    pellets: list[Pellet]
    timing_ms: float = 0.0


class Hole(Message):
    """One pipe opening: its image circle and the world centre of its top."""

    model_config = ConfigDict(extra="allow")
    pixel: Vec2
    radius_px: float
    position: Vec3


class HolesReply(Message):
    """`perception/holes` reply."""

    model_config = ConfigDict(extra="allow")
    holes: list[Hole]
    timing_ms: float = 0.0


class SeatReply(Message):
    """`perception/seat` reply."""

    model_config = ConfigDict(extra="allow")
    seated: bool
    dark_mm2: float
    cleared_mm2: float = 0.0  # surface turned light again: a pellet lying there moved
    filled_ratio: float = 0.0  # the place's own grey after / before (a pellet's top: < 0.88)
    timing_ms: float = 0.0


def _tool_down_quat(yaw: float) -> list[float]:
    """[qx, qy, qz, qw] of the tool pointing down, its x axis at `yaw` about +z."""
    return [math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0]


class Grasp(Message):
    """The TCP at a grasp, tool straight down: the pose the arm is sent, as decided once.

    `yaw` is the TCP's x axis about +z (a lying pellet's axis); the fingers close along
    the TCP's y axis, `closing_yaw` = yaw + pi/2. `quat` is the orientation of that yaw.
    """

    x: float
    y: float
    z: float
    yaw: float
    quat: Vec4

    @classmethod
    def down(cls, x: float, y: float, z: float, yaw: float) -> Grasp:
        """The tool straight down at (x, y, z), its x axis at `yaw`."""
        return cls(x=x, y=y, z=z, yaw=yaw, quat=_tool_down_quat(yaw))

    @property
    def closing_yaw(self) -> float:
        """Direction the fingers close along, in [0, pi)."""
        return (self.yaw + math.pi / 2) % math.pi

    def pose(self, x: float | None = None, y: float | None = None,
             z: float | None = None) -> list[float]:
        """[x, y, z, qx, qy, qz, qw] of this grasp, or of its orientation at another point."""
        return [self.x if x is None else x, self.y if y is None else y,
                self.z if z is None else z, *self.quat]

    def turned_half(self) -> Grasp:
        """The same grasp with the wrist turned half a turn (another arm configuration)."""
        yaw = self.yaw + math.pi if self.yaw <= 0 else self.yaw - math.pi
        return Grasp.down(self.x, self.y, self.z, yaw)


class Waypoint(Message):
    """A point of a pick path at push height: its section (0 = the centre) and world xy."""

    section: int
    x: float
    y: float


class PickPlan(Message):
    """The next pick, as the planner decided it: which pellet, its case, path and grasp.

    The gripper comes down at `path[0]` to `push_z` (at the grasp xy when `path` is empty),
    sweeps the path at `push_z` (pushing `hurdles` aside), moves to the grasp xy and
    descends to the grasp. A path that pushes nothing is swept at the grasp's own height.
    A nudge (`case` "nudge") is a push-only sweep with no target.
    """

    index: int = Field(description="the target's index in the detections (-1: a nudge)")
    state: PelletState | None = None
    case: str
    target: Pellet | None = None
    grasp: Grasp
    push_z: float = Field(description="TCP z along the path")
    path: list[Waypoint] = Field(default_factory=list)
    hurdles: list[int] = Field(default_factory=list, description="detection indices pushed")
    pushed_sections: list[int] = Field(default_factory=list)
    grip_shift: float = Field(
        0.0, ge=0.0, description="m from the target's centre to the grasp along its axis, "
        "towards its raised end (a slant pellet gripped off centre; 0: centred)",
    )
    reason: str = ""
    track: int | None = Field(None, description="the controller's track id of the target")
    push_only: bool = Field(False, description="sweep, back up and look again before picking")
    end_grip: bool = Field(
        False, description="the fingers close on the target's end faces, along its axis (a "
        "sleeping pellet whose long sides have no room), open to its length + 2 x "
        "planning.grasp_clearance",
    )
    doubtful: bool = Field(
        False, description="the target is in a cluster and no two of the pick view and the "
        "side views saw it alike (tree.confirm_clustered); a doubtful pellet is picked only "
        "after the last look from the side, when no pellet two views agree on is pickable",
    )

    @property
    def waypoints(self) -> list[Waypoint]:
        """The path with the centre (section 0) at its end."""
        return [*self.path, Waypoint(section=0, x=self.grasp.x, y=self.grasp.y)]

    @property
    def is_nudge(self) -> bool:
        """A sweep that stirs a blocked clutter (no pick)."""
        return self.case == "nudge"


class HeldPellet(Message):
    """How the pellet sits in the closed gripper: upright, or lying at an inclination."""

    upright: bool
    inclination: float = 0.0
    sign: float = Field(1.0, description="+1/-1: which way the quarter turn stands it up")
    sign_known: bool = Field(
        True, description="the sign is seen (a slant pellet's rising end), not guessed",
    )
    shift: float = Field(
        0.0, ge=0.0, description="m from the pellet's centre to the grip along its axis, "
        "towards the end the quarter turn raises",
    )


class PlaceTarget(Message):
    """Where a placement puts the held pellet: a pocket, a pipe, a drop point."""

    mode: str
    position: Vec3
    slot: int | None = None


class TruthPellet(Message):
    model_config = ConfigDict(extra="allow")
    id: int
    position: Annotated[list[float], Field(min_length=3, max_length=3)]
    quat: Annotated[list[float], Field(min_length=4, max_length=4)]
    state: Literal["standing", "sleeping", "slant"]
    location: Literal["pick_area", "gripper", "changeover", "bin", "grid", "hole", "table", "floor"]
    slot: int | None = None


class TruthCamera(Message):
    K: Annotated[list[float], Field(min_length=9, max_length=9)]
    T_world_camera: Mat16


class TruthMount(Message):
    T_flange_camera: Mat16


class TruthReply(Message):
    """`sim/truth` (sim only, for tests and benchmarks)."""

    model_config = ConfigDict(extra="allow")
    stamp: float
    pellets: list[TruthPellet]
    camera: TruthCamera
    mount: TruthMount


M = TypeVar("M", bound=Message)


def parse(model: type[M], data: bytes | bytearray | None) -> M:
    """Decode and validate a request payload, or raise BusError naming the bad field.

    Strictly: a string or a boolean where a number belongs is `invalid`, not converted.
    """
    obj = decode_object(data)
    try:
        return model.model_validate(obj, strict=True)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"]) or "payload"
        code = "unknown_field" if err["type"] == "extra_forbidden" else "invalid"
        if err["type"] == "missing":
            code = "missing_field"
        raise BusError(code, f"{loc}: {err['msg']}") from exc


SCHEMAS: dict[str, type[Message]] = {
    "robot/state": RobotState,
    "robot/move (request)": MoveRequest,
    "robot/move (reply)": MoveReply,
    "robot/gripper (request)": GripperRequest,
    "robot/gripper (reply)": GripperReply,
    "robot/estop": EstopMessage,
    "camera/capture, camera/image (attachment)": FrameHeader,
    "sim/truth (reply)": TruthReply,
    "sim/reset (request)": ResetRequest,
    "error reply": ErrorReply,
    "perception/detect, perception/pose (reply)": Detections,
    "perception/holes (reply)": HolesReply,
    "perception/seat (reply)": SeatReply,
    "events: pick.started.plan": PickPlan,
    "events: changeover.held": HeldPellet,
    "events: place.done.target": PlaceTarget,
}


def json_schemas() -> dict[str, Any]:
    """JSON Schema of every message, keyed by where it travels."""
    return {name: model.model_json_schema() for name, model in SCHEMAS.items()}


if __name__ == "__main__":
    print(json.dumps(json_schemas(), indent=2, sort_keys=True))
