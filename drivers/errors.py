"""The one error type of the drivers: a code the bus can report and a message."""

from __future__ import annotations

from typing import Literal

ErrorCode = Literal[
    "out_of_limits",
    "out_of_range",
    "unreachable",
    "outside_workspace",
    "self_collision",
    "invalid",
    "estop",
    "busy",
    "not_connected",
    "fault",
]


class MotionError(Exception):
    """A request the driver cannot honour; nothing was changed."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code: ErrorCode = code
        self.message = message

    def as_dict(self) -> dict[str, str]:
        """The bus contract's error object."""
        return {"code": self.code, "message": self.message}
