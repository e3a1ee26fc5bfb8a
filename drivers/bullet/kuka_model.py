"""The KUKA LBR iiwa with monopick's parallel gripper and wrist camera: URDF, loader, poses."""

from __future__ import annotations

import hashlib
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data

from cell.config import CellConfig
from cell.geometry import camera_down, flange_to_tcp, nominal_mount
from sim.world import RobotHandle

logger = logging.getLogger(__name__)

ARM_JOINTS = 7
FLANGE_OFFSET = 0.045  # lbr_iiwa_link_7 frame -> media flange, along link 7's z
PALM_SIZE = (0.04, 0.12, 0.03)  # x (non-closing), y (closing), z (tool axis)
FINGER_LENGTH = 0.09  # below the palm
FINGER_DEPTH = 0.016  # along the non-closing direction (flange x)
FINGER_THICKNESS = 0.008  # along the closing direction
PAD_THICKNESS = 0.003
PAD_HEIGHT = 0.025
PAD_FRICTION = 2.0
TIP_BELOW_TCP = 0.008  # the fingertips end this far beyond the TCP
CAMERA_BOX = (0.03, 0.03, 0.03)  # housing, behind the camera's eye
GEAR_RATIO = -1.0


@dataclass(frozen=True)
class RobotLinks:
    """Link and joint indices of the loaded robot, looked up by name."""

    arm: tuple[int, ...]
    fingers: tuple[int, int]  # prismatic joints = finger links
    pads: tuple[int, int]
    flange: int
    tcp: int
    palm: int
    camera: int


def _box_link(
    name: str,
    size: tuple[float, float, float],
    xyz: tuple[float, float, float],
    mass: float,
    rgba: str,
    collide: bool = True,
) -> str:
    """URDF text of a link made of one box."""
    sx, sy, sz = size
    ix = mass * (sy * sy + sz * sz) / 12
    iy = mass * (sx * sx + sz * sz) / 12
    iz = mass * (sx * sx + sy * sy) / 12
    origin = f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="0 0 0"/>'
    geom = f'<geometry><box size="{sx} {sy} {sz}"/></geometry>'
    col = f"<collision>{origin}{geom}</collision>" if collide else ""
    return (
        f'<link name="{name}"><inertial>{origin}<mass value="{mass}"/>'
        f'<inertia ixx="{ix:.3e}" ixy="0" ixz="0" iyy="{iy:.3e}" iyz="0" izz="{iz:.3e}"/>'
        f'</inertial><visual>{origin}{geom}<material name="{name}_m"><color rgba="{rgba}"/>'
        f"</material></visual>{col}</link>"
    )


def _frame_link(name: str) -> str:
    """URDF text of a massless frame with its inertial origin on the link frame."""
    return (
        f'<link name="{name}"><inertial><origin xyz="0 0 0"/><mass value="0.001"/>'
        '<inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial></link>'
    )


def _fixed(
    name: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...],
    rpy: tuple[float, ...] = (0.0, 0.0, 0.0),
) -> str:
    """URDF text of a fixed joint."""
    return (
        f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz[0]} {xyz[1]} {xyz[2]}" rpy="{rpy[0]} {rpy[1]} {rpy[2]}"/></joint>'
    )


def gripper_urdf(cfg: CellConfig) -> str:
    """The links and joints added to link 7: flange, palm, fingers, pads, TCP, camera."""
    r = cfg.robot
    half = r.gripper_max_width / 2
    palm_z = PALM_SIZE[2]
    parts = [
        _frame_link("flange"),
        _fixed("flange_joint", "lbr_iiwa_link_7", "flange", (0, 0, FLANGE_OFFSET)),
        _box_link("gripper_palm", PALM_SIZE, (0, 0, palm_z / 2), 0.4, "0.25 0.25 0.28 1"),
        _fixed("palm_joint", "flange", "gripper_palm", (0, 0, 0)),
    ]
    for side, sign in (("left", 1), ("right", -1)):
        # Joint value d puts the pad's inner face at sign * d along flange y.
        fy = sign * (PAD_THICKNESS + FINGER_THICKNESS / 2)
        py = sign * PAD_THICKNESS / 2
        parts += [
            _box_link(
                f"finger_{side}",
                (FINGER_DEPTH, FINGER_THICKNESS, FINGER_LENGTH),
                (0, fy, FINGER_LENGTH / 2),
                0.05,
                "0.6 0.6 0.62 1",
            ),
            f'<joint name="finger_{side}_joint" type="prismatic"><parent link="gripper_palm"/>'
            f'<child link="finger_{side}"/><origin xyz="0 0 {palm_z}" rpy="0 0 0"/>'
            f'<axis xyz="0 {sign} 0"/><limit effort="{r.gripper_max_force}" lower="0" '
            f'upper="{half}" velocity="{r.gripper_speed}"/><dynamics damping="0.0"/></joint>',
            _box_link(
                f"pad_{side}",
                (FINGER_DEPTH, PAD_THICKNESS, PAD_HEIGHT),
                (0, py, 0),
                0.01,
                "0.1 0.3 0.1 1",
            ),
            _fixed(
                f"pad_{side}_joint",
                f"finger_{side}",
                f"pad_{side}",
                (0, 0, FINGER_LENGTH - PAD_HEIGHT / 2),
            ),
        ]
    parts += [_frame_link("tcp"), _fixed("tcp_joint", "flange", "tcp", (0, 0, r.tcp_offset))]
    # Camera housing: a box just behind the eye (camera +z is the view direction).
    cam = cfg.camera
    parts += [
        _box_link("camera", CAMERA_BOX, (0, 0, -CAMERA_BOX[2] / 2 - 0.002), 0.1, "0.1 0.1 0.12 1"),
        _fixed("camera_joint", "flange", "camera", tuple(cam.mount_xyz), tuple(cam.mount_rpy)),
    ]
    return "\n".join(parts)


def robot_urdf_path(cfg: CellConfig) -> Path:
    """Write (once per geometry) the combined iiwa + gripper URDF and return its path."""
    data = Path(pybullet_data.getDataPath()) / "kuka_iiwa"
    text = (data / "model.urdf").read_text()
    text = text.replace('filename="meshes/', f'filename="{data / "meshes"}/')
    text = text.replace("</robot>", gripper_urdf(cfg) + "\n</robot>")
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = Path(tempfile.gettempdir()) / f"monopick_iiwa_{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".{id(text)}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def robot_links(client: int, body: int) -> RobotLinks:
    """Find the indices of the named links of a loaded robot body."""
    names = {
        p.getJointInfo(body, j, physicsClientId=client)[12].decode(): j
        for j in range(p.getNumJoints(body, physicsClientId=client))
    }
    return RobotLinks(
        arm=tuple(names[f"lbr_iiwa_link_{i + 1}"] for i in range(ARM_JOINTS)),
        fingers=(names["finger_left"], names["finger_right"]),
        pads=(names["pad_left"], names["pad_right"]),
        flange=names["flange"],
        tcp=names["tcp"],
        palm=names["gripper_palm"],
        camera=names["camera"],
    )


def load_robot_body(client: int, cfg: CellConfig, base_xy: tuple[float, float]) -> int:
    """Load the combined URDF with a fixed base at (x, y, 0)."""
    return p.loadURDF(
        str(robot_urdf_path(cfg)),
        basePosition=[base_xy[0], base_xy[1], 0.0],
        useFixedBase=True,
        flags=p.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=client,
    )


def load_kuka(client: int, cfg: CellConfig) -> RobotHandle:
    """Load the robot into a world at `layout.robot_base`, at home, gripper open, held."""
    bx, by = cfg.layout.robot_base
    body = load_robot_body(client, cfg, (bx, by))
    links = robot_links(client, body)
    half = cfg.robot.gripper_max_width / 2
    for j, q in zip(links.arm, cfg.robot.home, strict=True):
        p.resetJointState(body, j, q, physicsClientId=client)
        p.setJointMotorControl2(
            body, j, p.POSITION_CONTROL, targetPosition=q, force=500.0, physicsClientId=client
        )
    for j in links.fingers:
        p.resetJointState(body, j, half, physicsClientId=client)
        p.setJointMotorControl2(
            body,
            j,
            p.POSITION_CONTROL,
            targetPosition=half,
            force=cfg.robot.gripper_default_force,
            physicsClientId=client,
        )
    # The fingers are coupled like a rack-and-pinion gripper: they always stay centred.
    gear = p.createConstraint(
        body,
        links.fingers[0],
        body,
        links.fingers[1],
        p.JOINT_GEAR,
        [0, 1, 0],
        [0, 0, 0],
        [0, 0, 0],
        physicsClientId=client,
    )
    p.changeConstraint(
        gear,
        gearRatio=GEAR_RATIO,
        maxForce=2 * cfg.robot.gripper_max_force,
        erp=0.2,
        physicsClientId=client,
    )
    for link in links.pads:
        # No friction anchor: an anchored contact outlives the grip, and an opened pad
        # carried the released pellet off the change-over pedestal (1 set-down in 30)
        p.changeDynamics(
            body,
            link,
            lateralFriction=PAD_FRICTION,
            spinningFriction=0.01,
            rollingFriction=0.001,
            physicsClientId=client,
        )
    for link in (*links.fingers, links.palm):
        p.changeDynamics(body, link, lateralFriction=0.5, physicsClientId=client)
    logger.debug("loaded iiwa body %d at (%.3f, %.3f)", body, bx, by)
    return RobotHandle(body=body, finger_links=(*links.fingers, *links.pads))


# -- frames ------------------------------------------------------------------------------------
def mount_transform(cfg: CellConfig) -> np.ndarray:
    """The camera mount (OpenCV camera frame in the flange frame), 4x4."""
    return nominal_mount(cfg)


def tcp_transform(cfg: CellConfig) -> np.ndarray:
    """The TCP in the flange frame, 4x4 (a pure offset along the tool axis)."""
    return flange_to_tcp(cfg)


def capture_camera_pose(cfg: CellConfig) -> np.ndarray:
    """Camera pose of the capture view: straight down, capture_height above the origin."""
    return camera_down(cfg, 0.0, 0.0, cfg.camera.capture_height)


def capture_flange_pose(cfg: CellConfig) -> np.ndarray:
    """Flange pose that puts the camera in the capture view, 4x4."""
    return capture_camera_pose(cfg) @ np.linalg.inv(mount_transform(cfg))


def capture_pose(cfg: CellConfig) -> np.ndarray:
    """TCP pose (4x4) of the capture view: move the TCP here to take the overview image."""
    return capture_flange_pose(cfg) @ tcp_transform(cfg)
