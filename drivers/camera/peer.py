"""`cell camera`: a real camera as a Zenoh peer, serving captures exactly as the sim does.

A frame is worth only as much as its header's `T_world_flange`: perception places the
camera at that pose times the calibrated mount. With the camera on the wrist the pose of
the moment comes from the robot driver's `robot/state`, which carries the TCP, not the
flange. The TCP is by definition the flange moved `robot.tcp_offset` along the tool axis
(`cell.geometry.flange_to_tcp`: the fact the sim's arm model is built from and the
controller aims its views by), so the flange is the TCP moved back by the same offset:
exact wherever the driver and the cell share the config, with no second copy of the
kinematics here. A state counts only while the driver that sends it holds its liveliness
token; without one a capture is refused (`no_robot_state`), never sent with a stale pose.
With `--fixed-mount` the camera does not move: every frame carries the configured pose of
its mount (`camera_driver.fixed_pose`), like the paper's cell.

The peer stays up whatever the camera does: a frame that does not decode is answered
`bad_frame`, a camera that goes away `camera_lost`, and the peer opens it again every
`camera_driver.retry_s` until it is back.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from functools import partial

import numpy as np
import zenoh

from cell.bus import keys
from cell.bus.client import wait_alive
from cell.bus.codec import JSON, BusError, encode, error_reply
from cell.bus.messages import RobotState, frame_message, parse
from cell.bus.session import open_session
from cell.config import CellConfig, ConfigError
from cell.geometry import flange_to_tcp, matrix
from drivers.camera.sources import (
    BadFrameError,
    CameraLostError,
    Source,
    SourceError,
    SourceSpec,
    open_source,
    quiet_opencv,
)

logger = logging.getLogger(__name__)

POLL_S = 0.05  # the serving loop looks at the stop flag and the lost camera this often
ALIVE_CHECK_S = 1.5  # how long a start looks for another camera of the same cell


class FlangePose:
    """The flange pose of the latest `robot/state`, while a robot driver is alive."""

    def __init__(self, session: zenoh.Session, cfg: CellConfig) -> None:
        self._tcp_to_flange = np.linalg.inv(flange_to_tcp(cfg))
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, float] | None = None  # T_world_flange, stamp
        self._alive = False
        self._warned = False
        self._sub = session.declare_subscriber(keys.key(cfg.cell.id, keys.ROBOT_STATE),
                                               self._on_state)
        self._live = session.liveliness().declare_subscriber(
            keys.alive(cfg.cell.id, "driver"), self._on_alive, history=True)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = parse(RobotState, sample.payload.to_bytes())
        except BusError as exc:
            if not self._warned:  # once: a broken driver would fill the log at 50 Hz
                logger.warning("ignoring robot/state that does not validate: %s", exc.message)
                self._warned = True
            return
        T = matrix(state.tcp) @ self._tcp_to_flange
        with self._lock:
            self._latest = (T, state.stamp)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._alive = sample.kind == zenoh.SampleKind.PUT
            if not self._alive:
                self._latest = None  # the driver is gone: its last pose says nothing now
        logger.info("robot driver %s", "alive" if self._alive else "gone")

    def now(self) -> tuple[np.ndarray, float]:
        """(T_world_flange, the robot's stamp of it); BusError('no_robot_state') without one."""
        with self._lock:
            alive, latest = self._alive, self._latest
        if not alive:
            raise BusError("no_robot_state", "no robot driver is alive (alive/driver) to give "
                           "the flange pose; start it, or run `cell camera --fixed-mount`")
        if latest is None:
            raise BusError("no_robot_state", "no robot/state received yet from the driver")
        return latest

    def close(self) -> None:
        """Undeclare the subscribers."""
        self._sub.undeclare()
        self._live.undeclare()


class CameraPeer:
    """Serves `camera/capture` and publishes `camera/image` of one cell from a Source."""

    def __init__(self, cfg: CellConfig, session: zenoh.Session, source: Source,
                 fixed_pose: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.source = source
        self.fixed_pose = fixed_pose
        self.frame_id = 0
        self.lost: str | None = None  # why, while the camera is lost
        self._retry_at = 0.0
        self._queries: queue.Queue[tuple[zenoh.Query, float]] = queue.Queue()
        k = partial(keys.key, cfg.cell.id)
        self._flange = FlangePose(session, cfg) if fixed_pose is None else None
        self._image_pub = session.declare_publisher(k(keys.CAMERA_IMAGE))
        # complete: a get that wants one complete answer comes here, as to the sim's camera
        self._queryable = session.declare_queryable(k(keys.CAMERA_CAPTURE), self._on_query,
                                                    complete=True)
        self._token = session.liveliness().declare_token(keys.alive(cfg.cell.id, "camera"))
        mount = "fixed mount" if fixed_pose is not None else "eye-in-hand (robot/state)"
        logger.info("camera ready: cell %s, %s, %s %s", cfg.cell.id, source.spec, mount,
                    source.reported())

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.put((query, time.monotonic()))  # served one at a time, in order

    def run(self, stop: threading.Event) -> None:
        """Serve until `stop` is set."""
        while not stop.is_set():
            if self.lost is not None and time.monotonic() >= self._retry_at:
                self._reopen()
            try:
                query, arrived = self._queries.get(timeout=POLL_S)
            except queue.Empty:
                continue
            self._serve(query, arrived)

    def close(self) -> None:
        """Undeclare everything (the source is its owner's to disconnect)."""
        self._queryable.undeclare()
        self._token.undeclare()
        if self._flange is not None:
            self._flange.close()
        while not self._queries.empty():
            query, _ = self._queries.get_nowait()
            self._reply(query, error_reply("camera_lost", "the camera driver is stopping"))

    def _serve(self, query: zenoh.Query, arrived: float) -> None:
        try:
            data, attachment = self._capture(arrived)
        except BusError as exc:
            self._reply(query, exc.reply())
            return
        except Exception as exc:  # a bug must not take the camera down; say what happened
            logger.exception("capture failed")
            self._reply(query, error_reply("internal", f"{type(exc).__name__}: {exc}"))
            return
        query.reply(query.key_expr, data, attachment=attachment)
        query.drop()
        self._image_pub.put(data, attachment=attachment)

    def _capture(self, arrived: float) -> tuple[bytes, bytes]:
        """The next frame and its header, or BusError saying why there is none."""
        if time.monotonic() - arrived > self.cfg.camera.max_wait_s:
            raise BusError("busy", "this capture waited longer than camera.max_wait_s for "
                           "the camera; retry")
        if self.lost is not None:
            raise BusError("camera_lost", f"{self.lost}; trying to open it again every "
                           f"{self.cfg.camera_driver.retry_s:g} s")
        self._pose()  # refused before a file's frame is spent on it
        try:
            rgb = self.source.read(self.cfg.camera_driver.frame_timeout_s)
        except CameraLostError as exc:
            self._lose(str(exc))
            raise BusError("camera_lost", str(exc)) from exc
        except BadFrameError as exc:
            raise BusError("bad_frame", str(exc)) from exc
        T_world_flange, stamp = self._pose()  # the pose when the frame arrived
        message = frame_message(rgb, self.frame_id, stamp, T_world_flange)
        self.frame_id += 1
        return message

    def _pose(self) -> tuple[np.ndarray, float]:
        """The frame's T_world_flange and stamp: robot time eye-in-hand, wall time fixed."""
        if self._flange is not None:
            return self._flange.now()
        assert self.fixed_pose is not None
        return self.fixed_pose, time.time()

    def _lose(self, reason: str) -> None:
        logger.warning("camera lost: %s", reason)
        self.source.disconnect()
        self.lost = reason
        self._retry_at = time.monotonic() + self.cfg.camera_driver.retry_s

    def _reopen(self) -> None:
        try:
            self.source.connect()
        except SourceError as exc:
            logger.debug("camera still lost: %s", exc)
            self._retry_at = time.monotonic() + self.cfg.camera_driver.retry_s
            return
        logger.warning("camera back: %s %s", self.source.spec, self.source.reported())
        self.lost = None

    def _reply(self, query: zenoh.Query, obj: dict[str, object]) -> None:
        query.reply(query.key_expr, encode(obj), encoding=JSON)
        query.drop()


def fixed_mount_pose(cfg: CellConfig) -> np.ndarray:
    """`camera_driver.fixed_pose` as a 4x4 transform; ConfigError when it is not set."""
    pose = cfg.camera_driver.fixed_pose
    if pose is None:
        raise ConfigError("camera_driver.fixed_pose", "--fixed-mount needs the pose of the "
                          "camera's mount in the world, [x, y, z, qx, qy, qz, qw]")
    return matrix(pose)


def main(cfg: CellConfig, spec: SourceSpec, fixed_mount: bool = False,
         stop: threading.Event | None = None) -> int:
    """Serve the camera until stopped (SIGINT/SIGTERM or `stop`).

    Raises SourceError (the source cannot be opened, or another camera of this cell is on
    the bus) and ConfigError (`--fixed-mount` without a pose): one line, exit status 2.
    """
    stop = stop or threading.Event()
    quiet_opencv()
    fixed = fixed_mount_pose(cfg) if fixed_mount else None
    settings = cfg.camera_driver
    if spec.kind in ("video", "images") and any(
            v is not None for v in (settings.width, settings.fps, settings.exposure,
                                    settings.gain)):
        logger.warning("%s: camera_driver size, fps, exposure and gain are for a device or "
                       "a stream; a file is served as it is", spec)
    source = open_source(spec, settings)
    try:
        with open_session(cfg.bus, listen=False, role="camera") as session:
            if wait_alive(session, keys.alive(cfg.cell.id, "camera"), timeout=ALIVE_CHECK_S):
                raise SourceError(f"a camera for cell {cfg.cell.id!r} is already on the bus; "
                                  "not starting a second (another cell.id, or stop it)")
            peer = CameraPeer(cfg, session, source, fixed)
            try:
                peer.run(stop)
            finally:
                peer.close()
    finally:
        source.disconnect()
    return 0
