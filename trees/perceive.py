"""Capture, segment and pose stages: frames and detections onto the blackboard (/perception)."""

from __future__ import annotations

from typing import Any

from py_trees.common import Access

from cell.bus import keys
from cell.bus.codec import decode_object, encode
from trees.bus_action import BusAction, Failure, Reply, Request
from trees.common import get

PERCEPTION_TIMEOUT_S = 10.0


class Capture(BusAction):
    """Takes a frame with the wrist camera: /perception/frame and /perception/header."""

    def __init__(self, name: str = "Capture", view: str = "pick_area") -> None:
        super().__init__(name)
        self.view = view
        self.bb = self.attach_blackboard_client(name=name, namespace="perception")
        for key in ("frame", "header", "view"):
            self.bb.register_key(key, access=Access.WRITE)

    def first_request(self) -> Request:
        return Request(keys.CAMERA_CAPTURE, timeout=10.0)

    def on_reply(self, reply: Reply) -> Request | None:
        if reply.attachment is None:
            raise Failure("bad_frame", "camera/capture reply has no FrameHeader")
        header = decode_object(reply.attachment)
        self.bb.frame = reply.payload
        self.bb.header = header
        self.bb.view = self.view
        self.feedback_message = f"frame {header.get('frame_id')} of {self.view}"
        return None


class Segment(BusAction):
    """perception/segment of the last frame: /perception/regions."""

    def __init__(self, name: str = "Segment", plane_z: float = 0.0) -> None:
        super().__init__(name)
        self.plane_z = plane_z
        self.bb = self.attach_blackboard_client(name=name, namespace="perception")
        self.bb.register_key("frame", access=Access.READ)
        self.bb.register_key("header", access=Access.READ)
        self.bb.register_key("regions", access=Access.WRITE)
        self.bb.register_key("segment_ms", access=Access.WRITE)

    def first_request(self) -> Request:
        header: dict[str, Any] = dict(self.bb.header)
        if self.plane_z:
            header["plane_z"] = self.plane_z
        return Request(keys.PERCEPTION_SEGMENT, self.bb.frame, encode(header), PERCEPTION_TIMEOUT_S)

    def on_reply(self, reply: Reply) -> Request | None:
        body = reply.body or {}
        self.bb.regions = body.get("regions", [])
        self.bb.segment_ms = float(body.get("timing_ms", 0.0))
        self.feedback_message = f"{len(self.bb.regions)} regions"
        return None


class Pose(BusAction):
    """perception/pose reusing the regions: /perception/detections (world frame).

    `plane_z` is the height of the surface the pellets lie on (0: the table).
    """

    def __init__(self, name: str = "Pose", plane_z: float = 0.0) -> None:
        super().__init__(name)
        self.plane_z = plane_z
        self.bb = self.attach_blackboard_client(name=name, namespace="perception")
        for key in ("frame", "header", "regions", "segment_ms"):
            self.bb.register_key(key, access=Access.READ)
        self.bb.register_key("detections", access=Access.WRITE)
        self.bb.register_key("pose_ms", access=Access.WRITE)

    def first_request(self) -> Request:
        header: dict[str, Any] = dict(self.bb.header)
        header["regions"] = self.bb.regions
        if self.plane_z:
            header["plane_z"] = self.plane_z
        return Request(keys.PERCEPTION_POSE, self.bb.frame, encode(header), PERCEPTION_TIMEOUT_S)

    def on_reply(self, reply: Reply) -> Request | None:
        body = reply.body or {}
        self.bb.detections = body.get("pellets", [])
        self.bb.pose_ms = float(body.get("timing_ms", 0.0))
        if self.ctx is not None and self.ctx.tracker is not None:
            frame_ms = float(get(self.bb, "segment_ms", 0.0)) + self.bb.pose_ms
            self.ctx.tracker.perception_ms.append(frame_ms)
        self.feedback_message = f"{len(self.bb.detections)} pellets"
        return None


class Holes(BusAction):
    """perception/holes of the last frame: /perception/holes."""

    def __init__(self, name: str = "FindHoles") -> None:
        super().__init__(name)
        self.bb = self.attach_blackboard_client(name=name, namespace="perception")
        self.bb.register_key("frame", access=Access.READ)
        self.bb.register_key("header", access=Access.READ)
        self.bb.register_key("holes", access=Access.WRITE)

    def first_request(self) -> Request:
        return Request(
            keys.PERCEPTION_HOLES, self.bb.frame, encode(self.bb.header), PERCEPTION_TIMEOUT_S
        )

    def on_reply(self, reply: Reply) -> Request | None:
        holes = (reply.body or {}).get("holes", [])
        if not holes:
            raise Failure("no_holes", "no pipe openings found on the hole plate")
        self.bb.holes = holes
        self.feedback_message = f"{len(holes)} holes"
        return None
