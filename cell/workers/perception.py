"""`cell perception`: a perception worker peer serving segment, pose, detect and holes."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from pydantic import ValidationError

from cell.bus import keys
from cell.bus.codec import JSON, BusError, decode_object, encode, error_reply
from cell.bus.messages import FrameHeader
from cell.bus.pool import worker_key
from cell.bus.session import open_session
from cell.config import CellConfig
from cell.stations import grid_tray, hole_plate
from cell.vision.calibration import (
    Calibration,
    CalibrationError,
    calibration_path,
    default_state_dir,
    is_camera_matrix,
    is_rigid,
)
from cell.vision.camera import CameraModel
from cell.vision.holes import SeatPlace, detect_holes, seat_check
from cell.vision.learned import ModelError, OrientationModel
from cell.vision.overlay import draw, to_png
from cell.vision.pipeline import FrameResult, pose_regions, segment_frame
from cell.vision.pose import PelletSpec
from cell.vision.segmentation import Region, regions_from_mask

logger = logging.getLogger(__name__)

SERVICES = (
    keys.PERCEPTION_SEGMENT,
    keys.PERCEPTION_POSE,
    keys.PERCEPTION_DETECT,
    keys.PERCEPTION_HOLES,
    keys.PERCEPTION_SEAT,
)
PACKAGED_MODEL = Path(__file__).resolve().parents[1] / "data" / "orientation.npz"


def load_model(cfg: CellConfig) -> OrientationModel | None:
    """The PCA+SVR orientation model: the configured file, else the packaged one."""
    path = Path(cfg.perception.model_path) if cfg.perception.model_path else PACKAGED_MODEL
    if not path.exists():
        logger.warning("no orientation model at %s: isolated pellets fall back to SVD", path)
        return None
    try:
        return OrientationModel.load(path)
    except ModelError as exc:
        logger.error("orientation model refused: %s; isolated pellets fall back to SVD", exc)
        return None


EXTRA_FIELDS = ("camera", "regions", "save_overlay", "top_z", "plane_z", "at", "station",
                "filled", "reference")
MAX_REGIONS = 64  # regions a request may send for reuse
MAX_CONTOUR_POINTS = 4000  # points of one such contour (a pellet's has a few hundred)
MAX_PLANE_Z = 0.5  # m: the highest surface pellets may lie on (the pedestal is 0.10)
MAX_REACH = 5.0  # m: a point asked about (a pipe) lies within this of the world origin
SEAT_POSE_TOL = (0.002, math.radians(0.5))  # m, rad: the two frames of a seat check agree
MAX_FILLED = 64  # places a seat check keeps out beside its own
SEAT_MARGIN = 0.002  # m beyond a pipe's bore or a pocket that a seat check keeps out


def seat_place(cfg: CellConfig, station: str, at: tuple[float, float]) -> SeatPlace:
    """The pipe (`hole`) or grid pocket (`grid`) at `at` as the seat check sees it.

    Kept out: the pipe or pocket, and what a pellet standing anywhere inside it hides.
    The face looked at for the seated pellet's top is what its top covers however far it
    stands off the centre (1 mm to spare).
    """
    r, length = cfg.pellet.diameter / 2, cfg.pellet.length
    if station == "grid":
        tray = grid_tray(cfg)
        slack = tray.slot_size / 2 - r
        return SeatPlace(at, tray.base + tray.pocket_depth, tray.base + length,
                         max(r - slack - 0.001, 0.002), tray.slot_size / 2 + 0.001,
                         tray.slot_size / 2 + SEAT_MARGIN, length)
    plate = hole_plate(cfg)
    slack = plate.inner_diameter / 2 - r
    return SeatPlace(at, plate.thickness, plate.thickness + length,
                     max(r - slack - 0.001, 0.002), plate.outer_diameter / 2 + 0.001,
                     plate.inner_diameter / 2 + SEAT_MARGIN, length)


def _check_extra(extra: dict[str, Any]) -> None:
    """Refuse request fields beside the FrameHeader that have the wrong type."""
    if "camera" in extra and not isinstance(extra["camera"], dict):
        raise BusError("invalid", "camera: expected an object {K, dist?, T_world_camera}")
    if "regions" in extra and not isinstance(extra["regions"], list):
        raise BusError("invalid", "regions: expected a list of {contour: [[u, v], ...]}")
    regions = extra.get("regions") or []
    if len(regions) > MAX_REGIONS:
        raise BusError("too_large", f"regions: {len(regions)}; at most {MAX_REGIONS}")
    for i, r in enumerate(regions):
        n = len(r.get("contour") or []) if isinstance(r, dict) else 0
        if n > MAX_CONTOUR_POINTS:
            raise BusError("too_large",
                           f"regions.{i}.contour: {n} points; at most {MAX_CONTOUR_POINTS}")
    if "save_overlay" in extra and not isinstance(extra["save_overlay"], bool):
        raise BusError("invalid", "save_overlay: expected true or false")
    for name in ("top_z", "plane_z"):
        value = extra.get(name, 0.0)
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not number or not math.isfinite(value):
            raise BusError("invalid", f"{name}: expected a finite number (m)")
        if not 0.0 <= value <= MAX_PLANE_Z:
            raise BusError("out_of_range", f"{name}: {value} m; expected 0..{MAX_PLANE_Z} m")
    points = [("at", extra["at"])] if "at" in extra else []
    filled = extra.get("filled", [])
    if not isinstance(filled, list) or len(filled) > MAX_FILLED:
        raise BusError("invalid", f"filled: expected a list of at most {MAX_FILLED} [x, y]")
    points += [(f"filled.{i}", f) for i, f in enumerate(filled)]
    for name, point in points:
        if not (isinstance(point, list) and len(point) in (2, 3) and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                and abs(v) <= MAX_REACH for v in point)):
            raise BusError("invalid", f"{name}: expected [x, y] or [x, y, z], finite, within "
                           f"{MAX_REACH} m")
    if extra.get("station", "hole") not in ("hole", "grid"):
        raise BusError("invalid", "station: expected \"hole\" or \"grid\"")
    if "reference" in extra and not isinstance(extra["reference"], dict):
        raise BusError("invalid", "reference: expected the FrameHeader of the frame before")


class Frame:
    """A decoded request frame: pixels, header and the camera to use for it."""

    def __init__(
        self, rgb: np.ndarray, header: FrameHeader, cam: CameraModel, extra: dict[str, Any],
        cell: str,
    ) -> None:
        self.cell = cell  # the cell that asked (a worker may serve several)
        self.rgb = rgb
        self.header = header
        self.cam = cam
        self.extra = extra
        self.before: np.ndarray | None = None  # perception/seat: the frame before


class PerceptionWorker:
    """Serves the perception keys of DESIGN.md from the pure functions of cell.vision."""

    def __init__(self, cfg: CellConfig, session: zenoh.Session, name: str = "0",
                 cells: list[str] | None = None) -> None:
        self.cfg = cfg
        self.session = session
        self.name = name
        self.cells = list(cells or cfg.perception.cells or [cfg.cell.id])
        self.spec = PelletSpec(cfg.pellet.diameter, cfg.pellet.length)
        # each cell's calibration and the mtime of its file when it was loaded
        self._calibrations: dict[str, tuple[float, Calibration | None]] = {}
        self._after_reply: list[Callable[[], None]] = []  # work once the reply is out
        for cell in self.cells:
            self._reload_calibration(cell)
        self.model = load_model(cfg) if cfg.perception.isolated == "pca_svr" else None
        # the shared keys (any worker: plain tools) and this worker's own (the pool's)
        self._queryables: list[tuple[str, str, zenoh.Queryable]] = [
            (cell, s, session.declare_queryable(k, complete=True))
            for cell in self.cells for s in SERVICES
            for k in (keys.key(cell, s), worker_key(cell, name, s))
        ]
        self._overlays = {cell: session.declare_publisher(
            keys.key(cell, keys.PERCEPTION_OVERLAY), encoding="image/png") for cell in self.cells}
        self._tokens = [session.liveliness().declare_token(keys.alive(cell, f"perception/{name}"))
                        for cell in self.cells]
        self._handlers: dict[str, Callable[[Frame], dict[str, Any]]] = {
            keys.PERCEPTION_SEGMENT: self.on_segment,
            keys.PERCEPTION_POSE: self.on_pose,
            keys.PERCEPTION_DETECT: self.on_detect,
            keys.PERCEPTION_HOLES: self.on_holes,
            keys.PERCEPTION_SEAT: self.on_seat,
        }

    def _reload_calibration(self, cell: str) -> Calibration | None:
        """(Re)load a cell's calibration file when it appears or changes (`cell calibrate`)."""
        path = calibration_path(self.cfg, cell)
        mtime0, cal0 = self._calibrations.get(cell, (0.0, None))
        try:
            mtime = path.stat().st_mtime
        except OSError:
            return cal0
        if mtime == mtime0:
            return cal0
        try:
            cal = Calibration.load(path)
            cal.check_fits(self.cfg.camera.width, self.cfg.camera.height)
        except CalibrationError as exc:
            logger.error("calibration of cell %s rejected: %s", cell, exc)
            self._calibrations[cell] = (mtime, None)
            return None
        self._calibrations[cell] = (mtime, cal)
        logger.info("calibration of cell %s: %s (rms %.3f px)", cell, path, cal.rms_px)
        return cal

    def run(self, stop: threading.Event) -> None:
        """Answer requests until `stop` is set."""
        while not stop.is_set():
            busy = False
            for cell, service, queryable in self._queryables:
                query = queryable.try_recv()
                if query is not None:
                    busy = True
                    self._serve(cell, service, query)
            if not busy:
                time.sleep(0.001)

    def close(self) -> None:
        """Undeclare the services."""
        for _, _, q in self._queryables:
            q.undeclare()
        for token in self._tokens:
            token.undeclare()

    def _serve(self, cell: str, service: str, query: zenoh.Query) -> None:
        """Answer one query; every query gets exactly one JSON reply, errors included."""
        try:
            frame = self.decode(query, frames=2 if service == keys.PERCEPTION_SEAT else 1,
                                cell=cell)
            body = encode(self._handlers[service](frame))
        except BusError as exc:
            body = encode(exc.reply())
        except Exception as exc:  # keep serving; say what went wrong
            logger.exception("%s failed", service)
            body = encode(error_reply("internal", f"{type(exc).__name__}: {exc}"))
        try:
            query.reply(query.key_expr, body, encoding=JSON)
        finally:
            query.drop()
        while self._after_reply:  # off the critical path: the requester has its answer
            self._after_reply.pop(0)()

    # -- decoding --------------------------------------------------------------------------
    def decode(self, query: zenoh.Query, frames: int = 1, cell: str | None = None) -> Frame:
        """Pixels + FrameHeader attachment → Frame, or BusError naming what is wrong.

        `frames` = 2 (perception/seat): the payload is two frames of the header's size, the
        one the header is of, then the one before (`Frame.before`).
        """
        if query.attachment is None:
            raise BusError(
                "missing_header", "a frame request needs the FrameHeader JSON as attachment"
            )
        raw = decode_object(query.attachment.to_bytes())
        extra: dict[str, Any] = {k: raw.pop(k) for k in EXTRA_FIELDS if k in raw}
        _check_extra(extra)
        try:
            header = FrameHeader.model_validate(raw, strict=True)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "header"
            code = "missing_field" if err["type"] == "missing" else "invalid"
            raise BusError(code, f"FrameHeader.{loc}: {err['msg']}") from exc
        data = query.payload.to_bytes() if query.payload is not None else b""
        if not data:
            raise BusError("bad_frame", "empty payload: a frame request carries rgb8 pixels")
        size = header.width * header.height * 3
        expected = frames * size
        if len(data) != expected:
            raise BusError(
                "bad_frame",
                f"payload has {len(data)} bytes; {frames} {header.width}x{header.height} "
                f"rgb8 frame(s) need {expected}",
            )
        pixels = np.frombuffer(data, np.uint8).reshape(frames, header.height, header.width, 3)
        rgb = pixels[0]
        cell = cell or self.cells[0]
        cam = self._camera(header, extra, cell)
        plane_z = float(extra.get("plane_z", 0.0))
        if plane_z:  # pellets stand on a surface at plane_z (a pedestal): shift the camera
            T = cam.T_world_camera.copy()
            T[2, 3] -= plane_z
            cam = CameraModel(cam.K, cam.dist, T)
        out = Frame(rgb, header, cam, extra, cell)
        if frames == 2:
            out.before = pixels[1]
        return out

    def _camera(self, header: FrameHeader, extra: dict[str, Any], cell: str) -> CameraModel:
        override = extra.get("camera")
        if override is not None:
            try:
                K = np.asarray(override["K"], np.float64).reshape(3, 3)
                dist = np.asarray(override.get("dist", [0, 0, 0, 0, 0]), np.float64).reshape(-1)
                T = np.asarray(override["T_world_camera"], np.float64).reshape(4, 4)
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                raise BusError(
                    "invalid", f"camera: needs K [9] and T_world_camera [16] ({exc})"
                ) from exc
            if len(dist) not in (0, 4, 5, 8, 12, 14):
                raise BusError("invalid", f"camera.dist: {len(dist)} numbers (OpenCV: 4, 5, 8...)")
            if not (
                np.all(np.isfinite(K)) and np.all(np.isfinite(T)) and np.all(np.isfinite(dist))
            ):
                raise BusError("invalid", "camera: numbers must be finite")
            if not is_camera_matrix(K):
                raise BusError("invalid", "camera.K is not a camera matrix (fx, fy > 0, "
                               "K[2][2] = 1, invertible)")
            if not is_rigid(T):
                raise BusError("invalid", "camera.T_world_camera is not a rigid transform")
            return CameraModel(K, dist, T)
        calibration = self._reload_calibration(cell)
        if calibration is None:
            raise BusError(
                "no_calibration",
                f"this worker has no calibration of cell {cell}: run `cell calibrate` or "
                "send camera in the header",
            )
        try:
            calibration.check_fits(header.width, header.height)
        except CalibrationError as exc:
            raise BusError("calibration_mismatch", str(exc)) from exc
        T_world_flange = np.asarray(header.T_world_flange).reshape(4, 4)
        if not is_rigid(T_world_flange):
            raise BusError("invalid", "FrameHeader.T_world_flange is not a rigid transform")
        return calibration.camera(T_world_flange)

    # -- services --------------------------------------------------------------------------
    def on_segment(self, frame: Frame) -> dict[str, Any]:
        """Regions of the frame."""
        t0 = time.perf_counter()
        result = segment_frame(frame.rgb, frame.cam, self.spec, self.cfg.perception.segmentation)
        ms = (time.perf_counter() - t0) * 1000
        return {
            "frame_id": frame.header.frame_id,
            "regions": [r.to_json() for r in result.regions],
            "timing_ms": round(ms, 3),
        }

    def on_pose(self, frame: Frame) -> dict[str, Any]:
        """Detections, reusing regions sent in the attachment if any."""
        if "regions" in frame.extra:
            t0 = time.perf_counter()
            result = self._result_from_regions(frame)
            seg_ms = (time.perf_counter() - t0) * 1000
            return self._pose(frame, result, seg_ms)
        return self.on_detect(frame)

    def on_detect(self, frame: Frame) -> dict[str, Any]:
        """Segment and pose."""
        t0 = time.perf_counter()
        result = segment_frame(frame.rgb, frame.cam, self.spec, self.cfg.perception.segmentation)
        return self._pose(frame, result, (time.perf_counter() - t0) * 1000)

    def _pose(self, frame: Frame, result: FrameResult, seg_ms: float) -> dict[str, Any]:
        t0 = time.perf_counter()
        result.pellets = pose_regions(
            frame.rgb, result, frame.cam, self.spec, self.cfg.perception.isolated, self.model,
            self.cfg.perception.cluster,
        )
        pose_ms = (time.perf_counter() - t0) * 1000
        plane_z = float(frame.extra.get("plane_z", 0.0))
        for det in result.pellets:  # back from the shifted camera to the world
            det.position = (det.position[0], det.position[1], det.position[2] + plane_z)
        self._publish_overlay(
            frame, lambda: draw(frame.rgb, result.regions, result.pellets, frame.cam, self.spec)
        )
        return {
            "frame_id": frame.header.frame_id,
            "pellets": [d.to_json() for d in result.pellets],
            "regions": [r.to_json() for r in result.regions],
            "timing_ms": round(seg_ms + pose_ms, 3),
            "stages_ms": {"segment": round(seg_ms, 3), "pose": round(pose_ms, 3)},
        }

    def on_holes(self, frame: Frame) -> dict[str, Any]:
        """Pipe openings of the hole plate in the frame."""
        t0 = time.perf_counter()
        plate = hole_plate(self.cfg)
        top_z = float(frame.extra.get("top_z", plate.top_z))
        holes = detect_holes(frame.rgb, frame.cam, top_z, plate.inner_diameter)
        ms = (time.perf_counter() - t0) * 1000
        circles = [(h.pixel[0], h.pixel[1], h.radius_px) for h in holes]
        self._publish_overlay(frame, lambda: draw(frame.rgb, [], [], holes=circles))
        return {
            "frame_id": frame.header.frame_id,
            "holes": [h.to_json() for h in holes],
            "timing_ms": round(ms, 3),
        }

    def on_seat(self, frame: Frame) -> dict[str, Any]:
        """Whether the pellet let go at `at` (a pipe or a grid pocket) is seated: the frame
        against the one before it (`reference`, taken from the same pose)."""
        t0 = time.perf_counter()
        if "at" not in frame.extra or "reference" not in frame.extra:
            raise BusError("missing_field", "perception/seat needs at [x, y] and reference "
                           "(the FrameHeader of the frame before) beside the FrameHeader")
        try:
            ref = FrameHeader.model_validate(frame.extra["reference"], strict=True)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "reference"
            raise BusError("invalid", f"reference.{loc}: {err['msg']}") from exc
        if (ref.width, ref.height) != (frame.header.width, frame.header.height):
            raise BusError("invalid", "reference: the frame before has another size")
        a = np.asarray(ref.T_world_flange, float).reshape(4, 4)
        b = np.asarray(frame.header.T_world_flange, float).reshape(4, 4)
        turn = math.acos(max(-1.0, min(1.0, (float(np.trace(a[:3, :3].T @ b[:3, :3])) - 1) / 2)))
        if float(np.linalg.norm(a[:3, 3] - b[:3, 3])) > SEAT_POSE_TOL[0] or turn > SEAT_POSE_TOL[1]:
            raise BusError("invalid", "reference: the frame before was taken from another pose "
                           "(a seat check compares one view)")
        assert frame.before is not None
        x, y = (float(v) for v in frame.extra["at"][:2])
        seat = seat_check(frame.before, frame.rgb, frame.cam,
                          seat_place(self.cfg, frame.extra.get("station", "hole"), (x, y)),
                          frame.extra.get("filled", []))
        return {"frame_id": frame.header.frame_id, **seat.to_json(),
                "timing_ms": round((time.perf_counter() - t0) * 1000, 3)}

    def _result_from_regions(self, frame: Frame) -> FrameResult:
        import cv2

        mask = np.zeros(frame.rgb.shape[:2], np.uint8)
        try:
            contours = [
                np.asarray(r["contour"], np.int32).reshape(-1, 1, 2) for r in frame.extra["regions"]
            ]
        except (KeyError, TypeError, ValueError) as exc:
            raise BusError(
                "invalid", f"regions: each needs a contour [[u, v], ...] ({exc})"
            ) from exc
        cv2.drawContours(mask, contours, -1, 255, thickness=cv2.FILLED)
        from cell.vision.pipeline import single_area_px

        regions: list[Region] = regions_from_mask(mask, single_area_px(frame.cam, self.spec))
        return FrameResult(mask, regions)

    def _publish_overlay(self, frame: Frame, draw_it: Callable[[], np.ndarray]) -> None:
        """Draw, encode and publish the overlay once the reply is sent."""
        self._after_reply.append(lambda: self._put_overlay(frame, draw_it()))

    def _put_overlay(self, frame: Frame, bgr: np.ndarray) -> None:
        png = to_png(bgr)
        self._overlays[frame.cell].put(png, attachment=encode({"frame_id": frame.header.frame_id}))
        if frame.extra.get("save_overlay"):
            out = Path(self.cfg.perception.overlay_dir or default_state_dir() / "overlays")
            out.mkdir(parents=True, exist_ok=True)
            (out / f"frame_{frame.header.frame_id:06d}.png").write_bytes(png)


def main(cfg: CellConfig, stop: threading.Event, name: str = "0") -> int:
    """Run one perception worker until stopped."""
    with open_session(cfg.bus, listen=False, role="perception") as session:
        worker = PerceptionWorker(cfg, session, name)
        logger.info("perception worker %s ready", name)
        try:
            worker.run(stop)
        finally:
            worker.close()
    return 0
