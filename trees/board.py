"""The blackboard's keys, each named once with the type it holds.

Stages share state only through these keys. A stage declares what it reads and writes
(`Key.register`), and reads and writes through the key, so that a typo is an attribute
error at import time and mypy knows what comes back. The namespaces are by subsystem:
`/perception` (the last look), `/plan` (what the planner decided), `/robot` (the arm as
the bus reports it), `/place` (the placement's memory), `/cell` (the run) and `/errors`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar, cast

from py_trees.blackboard import Client
from py_trees.common import Access

from cell.bus.messages import Grasp, HeldPellet, Hole, Pellet, PickPlan
from trees.tracks import Tracks

T = TypeVar("T")
D = TypeVar("D")


@dataclass(frozen=True)
class StageError:
    """Why a stage failed: recovery branches and the cycle loop read it."""

    stage: str
    code: str
    message: str


@dataclass(frozen=True)
class Key(Generic[T]):
    """One blackboard key and the type of what it holds."""

    path: str

    def get(self, bb: Client, default: D) -> T | D:
        """The value, or `default` while it is not set."""
        try:
            return cast(T, bb.get(self.path))
        except KeyError:
            return default

    def read(self, bb: Client) -> T:
        """The value; KeyError if no stage has written it (a bug in the tree)."""
        return cast(T, bb.get(self.path))

    def write(self, bb: Client, value: T) -> None:
        """Set the value."""
        bb.set(self.path, value, overwrite=True)


AnyKey = Key[Any]
KeyLike = AnyKey | str  # a placement of your own may name its keys as strings


def register(bb: Client, reads: Sequence[KeyLike] = (), writes: Sequence[KeyLike] = ()) -> None:
    """Declare a client's access (a key both read and written is registered for writing)."""
    write_paths = {_path(k) for k in writes}
    for path in {_path(k) for k in reads} - write_paths:
        bb.register_key(path, access=Access.READ)
    for path in write_paths:
        bb.register_key(path, access=Access.WRITE)


def _path(key: KeyLike) -> str:
    return key.path if isinstance(key, Key) else key


# -- /perception: the last look ----------------------------------------------------------------
FRAME: Key[bytes] = Key("/perception/frame")  # rgb8 pixels of the last capture
HEADER: Key[dict[str, Any]] = Key("/perception/header")  # its FrameHeader
VIEW: Key[str] = Key("/perception/view")  # what the capture looked at
DETECTIONS: Key[list[Pellet]] = Key("/perception/detections")
PERCEPTION_MS: Key[float] = Key("/perception/timing_ms")  # worker time of the last look
HOLES: Key[list[Hole]] = Key("/perception/holes")
LOOK_PICKS: Key[int] = Key("/perception/look_picks")  # picks the look in use served (0: new)

# -- /plan: what the planner decided ---------------------------------------------------------
PICK: Key[PickPlan] = Key("/plan/pick")
HELD: Key[HeldPellet] = Key("/plan/held")  # how the pellet sits in the gripper
REGRASP: Key[Grasp] = Key("/plan/regrasp")  # the grip at the change-over pedestal
# the pellet in hand was stood up on the change-over pedestal (gripped there blind), not
# picked upright: it comes to the placement another way and sits in the fingers its own way
CHANGED_OVER: Key[bool] = Key("/plan/changed_over")
# the pellet changed over was centred both ways (closed on, turned a quarter, closed on
# again): one let go leaning, or seen standing. Its pads lie a quarter turn from a blind
# grip's, and it creeps along them another way on the way to a pipe
CENTRED: Key[bool] = Key("/plan/centred")
NUDGES: Key[int] = Key("/plan/nudges")  # nudges of a blocked clutter since the last pick

# -- /robot: the arm as the bus reports it --------------------------------------------------
ROBOT_STATE: Key[dict[str, Any]] = Key("/robot/state")  # the last robot/state sample
HOLDING: Key[bool] = Key("/robot/holding")
LAST_MOVE_S: Key[float] = Key("/robot/last_move_s")
REFUSED: Key[bool] = Key("/robot/refused")  # the last cycle failed on a refused move

# -- /cell: the run ------------------------------------------------------------------------
ALIVE: Key[set[str]] = Key("/cell/alive")  # liveliness tokens under alive/
HALTED: Key[bool] = Key("/cell/halted")  # the e-stop is engaged
CLEAR: Key[bool] = Key("/cell/clear")  # the pick area was seen empty
STUCK: Key[bool] = Key("/cell/stuck")  # only pellets that cannot be picked are left
STUCK_REASONS: Key[list[str]] = Key("/cell/stuck_reasons")
FULL: Key[bool] = Key("/cell/full")  # the placement has no room left: a normal end
PLACED: Key[int] = Key("/cell/placed")
CYCLES: Key[int] = Key("/cell/cycles")
RETRIES: Key[int] = Key("/cell/retries")
TRACKS: Key[Tracks] = Key("/cell/tracks")

# -- /errors -------------------------------------------------------------------------------
ERROR: Key[StageError | None] = Key("/errors/last")  # the last failure, until read
