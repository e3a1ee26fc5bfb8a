"""Where a real camera's frames come from: a device, a stream, a video file, a photo folder.

Two kinds of source, because their frames age differently. A device or a stream delivers
frames at its own rate whether anyone asks or not, and OpenCV queues them: a capture that
read the queue would get a frame taken before it was asked for (with a camera on the
wrist, one taken before the arm stopped). So a live source is read on its own thread all
the time, and a capture waits for the first frame that arrives after it asked. A file
delivers a frame only when asked: a video or a folder is served in order, one frame per
capture, and looped, so the same file gives the same frames in the same order (tests,
replays, benchmarks).

Three ways to fail, each its own exception: a source that cannot be opened at all
(`SourceError`: a missing device, an unreadable file; the command stops with one line),
one that goes away while serving (`CameraLostError`: unplugged, a stream cut, the file or the
photos gone; the peer answers `camera_lost` and opens it again until it is back), and a
frame that does not decode (`BadFrameError`: that capture is answered with an error, the next
one gets the next frame).
"""

from __future__ import annotations

import logging
import os
import threading
from abc import abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from cell.config import CameraDriverSection
from cell.vision.photos import IMAGE_SUFFIXES
from drivers.base import Device

logger = logging.getLogger(__name__)

Kind = Literal["device", "url", "video", "images"]
KINDS: tuple[Kind, ...] = ("device", "url", "video", "images")
OPEN_TIMEOUT_MS = 5000  # a stream that does not answer within this is not there
STOP_TIMEOUT_S = 3.0  # a reader thread blocked in OpenCV longer than this is left behind


class SourceError(RuntimeError):
    """The source cannot be opened: the message says which and why, in one line."""


class CameraLostError(RuntimeError):
    """The source went away while serving (unplugged, cut, the file or photos gone)."""


class BadFrameError(RuntimeError):
    """One frame did not decode; the source itself is still there."""


@dataclass(frozen=True)
class SourceSpec:
    """One source, as the command line names it: `--device 0`, `--video FILE`, ..."""

    kind: Kind
    target: str

    def __str__(self) -> str:
        return f"--{self.kind} {self.target}"


def quiet_opencv() -> None:
    """Keep OpenCV's and FFmpeg's own warnings off the console: a source that fails says
    why itself, in one line. (FFmpeg reads its level when OpenCV first opens a file.)"""
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET


def rgb(bgr: np.ndarray) -> np.ndarray:
    """OpenCV's BGR (or grey) frame as the bus's rgb8."""
    if bgr.ndim == 2:
        return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class Source(Device):
    """A camera: `read` gives the next frame as rgb8 (H x W x 3 uint8)."""

    live = False  # frames arrive on their own (a device, a stream), not one per read

    def __init__(self, spec: SourceSpec, settings: CameraDriverSection) -> None:
        self.spec = spec
        self.settings = settings

    @abstractmethod
    def read(self, timeout: float) -> np.ndarray:
        """The next frame; CameraLostError when the source is gone, BadFrameError if garbled."""

    def reported(self) -> dict[str, Any]:
        """What the source says it delivers (size, rate, exposure, gain where it tells)."""
        return {}


class ImageFolder(Source):
    """`--images DIR`: the photos of a folder by name, one per read, looped.

    The folder is listed at every read, so photos added or taken away while serving count
    at once; the next photo is the first whose name comes after the last one served. An
    emptied folder is a lost camera; filled again, it serves again from where it was.
    """

    def __init__(self, spec: SourceSpec, settings: CameraDriverSection) -> None:
        super().__init__(spec, settings)
        self.folder = Path(spec.target)
        self._last: str | None = None
        self._connected = False

    def _names(self) -> list[str]:
        try:
            return sorted(p.name for p in self.folder.iterdir()
                          if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        except OSError:
            return []

    def connect(self) -> None:
        if not self.folder.is_dir():
            raise SourceError(f"{self.spec}: not a folder")
        if not os.access(self.folder, os.R_OK | os.X_OK):
            raise SourceError(f"{self.spec}: not readable (permission denied)")
        if not self._names():
            raise SourceError(f"{self.spec}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def read(self, timeout: float) -> np.ndarray:
        names = self._names()
        if not names:
            raise CameraLostError(f"{self.spec}: no images left in the folder")
        name = next((n for n in names if self._last is None or n > self._last), names[0])
        self._last = name
        try:
            data = (self.folder / name).read_bytes()
        except OSError as exc:  # taken away between the listing and the read
            raise CameraLostError(f"{self.spec}: {name}: {exc.strerror}") from exc
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BadFrameError(f"{name} ({len(data)} bytes) does not decode as an image")
        return rgb(bgr)


class VideoFile(Source):
    """`--video FILE`: the frames of a video in order, one per read, looped.

    At its end the file is opened again from the start, so a file taken away while
    serving is a lost camera from the end of the pass it was in (the open file is read
    to its end), and serves again from its start when it is back.
    """

    def __init__(self, spec: SourceSpec, settings: CameraDriverSection) -> None:
        super().__init__(spec, settings)
        self.path = Path(spec.target)
        self._cap: cv2.VideoCapture | None = None
        self._first: np.ndarray | None = None  # read when opening, served by the first read
        self._count = 0
        self._next = 0  # index of the frame the next read returns

    def connect(self) -> None:
        if self._cap is not None:
            return
        if not self.path.exists():
            raise SourceError(f"{self.spec}: no such file")
        if not self.path.is_file():
            raise SourceError(f"{self.spec}: not a file")
        if not os.access(self.path, os.R_OK):
            raise SourceError(f"{self.spec}: not readable (permission denied)")
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise SourceError(f"{self.spec}: not a video OpenCV can read")
        ok, bgr = cap.read()
        if not ok:
            cap.release()
            raise SourceError(f"{self.spec}: holds no frame OpenCV can decode")
        self._cap, self._first = cap, rgb(bgr)
        self._count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self._next = 0

    def disconnect(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._first = None, None

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    def reported(self) -> dict[str, Any]:
        cap = self._cap
        if cap is None:
            return {}
        return {"frames": self._count, "fps": cap.get(cv2.CAP_PROP_FPS),
                "codec": _fourcc(cap.get(cv2.CAP_PROP_FOURCC))}

    def read(self, timeout: float) -> np.ndarray:
        if self._cap is None:
            raise CameraLostError(f"{self.spec}: not open")
        if self._first is not None:
            frame, self._first = self._first, None
            self._next = 1
            return frame
        ok, bgr = self._cap.read()
        if ok:
            self._next += 1
            return rgb(bgr)
        if 0 < self._next < self._count:  # a frame inside the file failed: skip it
            index = self._next
            self._next += 1
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, self._next)
            raise BadFrameError(f"frame {index} of {self.path.name} does not decode")
        self.disconnect()  # the end: from the start again, if the file is still there
        try:
            self.connect()
        except SourceError as exc:
            raise CameraLostError(str(exc)) from exc
        return self.read(timeout)


class LiveCapture(Source):
    """`--device N` or `--url URL`: an OpenCV VideoCapture read on its own thread."""

    live = True

    def __init__(self, spec: SourceSpec, settings: CameraDriverSection) -> None:
        super().__init__(spec, settings)
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._seq = 0
        self._lost: str | None = None
        self._reported: dict[str, Any] = {}

    def _open(self) -> cv2.VideoCapture:
        if self.spec.kind == "device":
            index = int(self.spec.target)
            if index < 0:
                raise SourceError(f"{self.spec}: a device index is 0 or more")
            cap = cv2.VideoCapture(index)
            if not cap.isOpened():
                raise SourceError(f"{self.spec}: no camera at this index (OpenCV cannot open "
                                  f"it: unplugged, in use, or no permission)")
            return cap
        cap = cv2.VideoCapture(self.spec.target, cv2.CAP_ANY,
                               [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, OPEN_TIMEOUT_MS,
                                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                                int(self.settings.frame_timeout_s * 1000)])
        if not cap.isOpened():
            raise SourceError(f"{self.spec}: cannot open the stream")
        return cap

    def connect(self) -> None:
        if self._cap is not None:
            return
        cap = self._open()
        self._reported = self._apply(cap)
        ok, bgr = cap.read()
        if not ok:
            cap.release()
            raise SourceError(f"{self.spec}: opened, but it gives no frames")
        self._cap, self._frame, self._seq, self._lost = cap, bgr, 1, None
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="camera-reader", daemon=True)
        self._thread.start()

    def _apply(self, cap: cv2.VideoCapture) -> dict[str, Any]:
        """Ask for the configured size, rate, exposure and gain; what the camera then says."""
        s = self.settings
        if s.width is not None and s.height is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, s.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, s.height)
        if s.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, s.fps)
        if s.exposure is not None:
            # manual exposure first: V4L2 says 1 for manual, the other backends 0.25
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1 if cap.getBackendName() == "V4L2" else 0.25)
            cap.set(cv2.CAP_PROP_EXPOSURE, s.exposure)
        if s.gain is not None:
            cap.set(cv2.CAP_PROP_GAIN, s.gain)
        return {"backend": cap.getBackendName(),
                "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                "fps": cap.get(cv2.CAP_PROP_FPS), "exposure": cap.get(cv2.CAP_PROP_EXPOSURE),
                "gain": cap.get(cv2.CAP_PROP_GAIN)}

    def reported(self) -> dict[str, Any]:
        return dict(self._reported)

    def _run(self) -> None:
        cap = self._cap
        assert cap is not None
        while not self._stop.is_set():
            ok, bgr = cap.read()
            with self._cond:
                if not ok:
                    self._lost = f"{self.spec}: no more frames (unplugged, or the stream ended)"
                    self._cond.notify_all()
                    return
                self._frame, self._seq = bgr, self._seq + 1
                self._cond.notify_all()

    def disconnect(self) -> None:
        self._stop.set()
        thread, cap = self._thread, self._cap
        self._thread, self._cap = None, None
        if thread is not None:
            thread.join(timeout=STOP_TIMEOUT_S)
            if thread.is_alive():  # blocked in the backend: releasing now could crash it
                logger.warning("%s: the reader is stuck in OpenCV; leaving it behind", self.spec)
                return
        if cap is not None:
            cap.release()

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    def read(self, timeout: float) -> np.ndarray:
        with self._cond:
            if self._cap is None:
                raise CameraLostError(f"{self.spec}: not open")
            seq = self._seq
            arrived = self._cond.wait_for(lambda: self._lost is not None or self._seq > seq,
                                          timeout)
            if self._lost is not None:
                raise CameraLostError(self._lost)
            if not arrived or self._frame is None:
                raise CameraLostError(f"{self.spec}: no frame for {timeout:.1f} s")
            frame = self._frame
        return rgb(frame)


SOURCES: dict[Kind, type[Source]] = {
    "device": LiveCapture, "url": LiveCapture, "video": VideoFile, "images": ImageFolder,
}


def open_source(spec: SourceSpec, settings: CameraDriverSection) -> Source:
    """The source connected, or SourceError saying in one line why it cannot be."""
    source = SOURCES[spec.kind](spec, settings)
    source.connect()
    return source


def _fourcc(code: float) -> str:
    n = int(code)
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00")
