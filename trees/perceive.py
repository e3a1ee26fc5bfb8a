"""Capture and perception stages: a frame, then one request for what it shows (/perception)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from cell.bus import keys
from cell.bus.codec import decode_object, encode
from cell.bus.messages import Detections, HolesReply, SeatReply
from trees import board
from trees.bus_action import BusAction, Failure, Reply, Request

PERCEPTION_TIMEOUT_S = 10.0
CAPTURE_TIMEOUT_S = 10.0


class Capture(BusAction):
    """Takes a frame with the wrist camera: /perception/frame and /perception/header."""

    def __init__(self, name: str = "Capture", view: str = "pick_area") -> None:
        super().__init__(name)
        self.view = view
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, writes=(board.FRAME, board.HEADER, board.VIEW))

    def first_request(self) -> Request:
        return Request(keys.CAMERA_CAPTURE, timeout=CAPTURE_TIMEOUT_S)

    def on_reply(self, reply: Reply) -> Request | None:
        if reply.attachment is None:
            raise Failure("bad_frame", "camera/capture reply has no FrameHeader")
        header = decode_object(reply.attachment)
        board.FRAME.write(self.bb, reply.payload)
        board.HEADER.write(self.bb, header)
        board.VIEW.write(self.bb, self.view)
        self.feedback_message = f"frame {header.get('frame_id')} of {self.view}"
        return None


def _frame_request(bb: Any, suffix: str, plane_z: float = 0.0) -> Request:
    """The last frame to a perception service (pixels + FrameHeader attachment)."""
    header = dict(board.HEADER.read(bb))
    if plane_z:
        header["plane_z"] = plane_z
    return Request(suffix, board.FRAME.read(bb), encode(header), PERCEPTION_TIMEOUT_S)


def _parse(model: type[Any], reply: Reply, suffix: str) -> Any:
    """A perception reply validated against its bus model, or a `bad_reply` failure."""
    try:
        return model.model_validate(reply.body)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "payload"
        raise Failure("bad_reply", f"{suffix}: {field}: {err['msg']}") from exc


class Detect(BusAction):
    """perception/detect of the last frame, segment and pose in one request: the detections.

    `plane_z` is the height of the surface the pellets lie on (0: the table).
    """

    def __init__(self, name: str = "Detect", plane_z: float = 0.0) -> None:
        super().__init__(name)
        self.plane_z = plane_z
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.FRAME, board.HEADER),
                       writes=(board.DETECTIONS, board.PERCEPTION_MS))

    def first_request(self) -> Request:
        return _frame_request(self.bb, keys.PERCEPTION_DETECT, self.plane_z)

    def on_reply(self, reply: Reply) -> Request | None:
        found: Detections = _parse(Detections, reply, keys.PERCEPTION_DETECT)
        board.DETECTIONS.write(self.bb, found.pellets)
        board.PERCEPTION_MS.write(self.bb, found.timing_ms)
        if self.ctx is not None and self.ctx.timing is not None:
            self.ctx.timing.on_perception(found.timing_ms, self.answered_by)
        self.feedback_message = f"{len(found.pellets)} pellets"
        return None


class Holes(BusAction):
    """perception/holes of the last frame: /perception/holes.

    `required`: finding none fails the stage (`no_holes`); else none is an answer too.
    """

    def __init__(self, name: str = "FindHoles", required: bool = True) -> None:
        super().__init__(name)
        self.required = required
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.FRAME, board.HEADER), writes=(board.HOLES,))

    def first_request(self) -> Request:
        return _frame_request(self.bb, keys.PERCEPTION_HOLES)

    def on_reply(self, reply: Reply) -> Request | None:
        found: HolesReply = _parse(HolesReply, reply, keys.PERCEPTION_HOLES)
        if not found.holes and self.required:
            raise Failure("no_holes", "no pipe openings found on the hole plate")
        board.HOLES.write(self.bb, found.holes)
        self.feedback_message = f"{len(found.holes)} holes"
        return None


def keep_frame(bb: Any, frame: board.Key[bytes], header: board.Key[Any]) -> None:
    """Keep the last capture (pixels and FrameHeader) under other keys: a seat check's
    frame before."""
    frame.write(bb, board.FRAME.read(bb))
    header.write(bb, board.HEADER.read(bb))


class Seat(BusAction):
    """perception/seat: the last frame against one taken from the same pose before.

    Fails `not_seated` when the pellet let go at `at()` (a pipe, a pocket of `station`) did
    not go in (it lies over the rim or beside, or never left the fingers), so that the cell
    never reports it placed. That failure is written, not reported: the tree around it
    (`trees/placement/seat.py`) feels the fingers first, then reports what it found.
    `filled()`: the places already filled (their pellets are no change to look for).
    `chain`: the frame looked at becomes the next check's frame before; after a pellet
    that did not go in, none (it may still roll: the next check must look anew first).
    """

    def __init__(self, name: str, station: str, before: board.Key[bytes],
                 before_header: board.Key[Any], at: Callable[[Any], list[float]],
                 filled: Callable[[Any], list[list[float]]], reads: tuple[Any, ...],
                 chain: bool = False) -> None:
        super().__init__(name)
        self.station, self.before, self.before_header = station, before, before_header
        self.at, self.filled, self.chain = at, filled, chain
        self.bb = self.attach_blackboard_client(name=name)
        board.register(self.bb, reads=(board.FRAME, board.HEADER, before, before_header, *reads),
                       writes=(before, before_header) if chain else ())

    def first_request(self) -> Request:
        header = {**board.HEADER.read(self.bb), "at": list(self.at(self.bb)[:2]),
                  "station": self.station, "filled": [list(f[:2]) for f in self.filled(self.bb)],
                  "reference": self.before_header.read(self.bb)}
        payload = board.FRAME.read(self.bb) + self.before.read(self.bb)
        return Request(keys.PERCEPTION_SEAT, payload, encode(header), PERCEPTION_TIMEOUT_S)

    def on_reply(self, reply: Reply) -> Request | None:
        found: SeatReply = _parse(SeatReply, reply, keys.PERCEPTION_SEAT)
        if self.chain and found.seated:
            keep_frame(self.bb, self.before, self.before_header)
        elif self.chain:  # a pellet left lying may still roll: the next check looks anew
            self.before.write(self.bb, None)  # type: ignore[arg-type]
        self.feedback_message = (f"seated {found.seated} ({found.dark_mm2:.0f} mm² dark "
                                 f"around, the place at {found.filled_ratio:.2f} of its light)")
        if not found.seated:  # a pellet lies around it, or nothing stands in it
            raise Failure("not_seated", f"the pellet let go at {self.at(self.bb)[:2]} did not "
                          f"go in: {found.dark_mm2:.0f} mm² around the {self.station} place "
                          f"turned black ({found.cleared_mm2:.0f} light again), the place "
                          f"kept {found.filled_ratio:.2f} of its light")
        return None

    def reports(self, failure: Failure) -> bool:
        """`not_seated` is the surrounding tree's to report (after feeling the fingers)."""
        return failure.code != "not_seated"
