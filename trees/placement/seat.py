"""After letting go into a pipe or pocket: seated, or why not, and where the pellet is now.

The seat check (perception/seat) says whether the pellet stands in its place. When it
does not, the pellet either lies over the rim or beside (the place counts as taken, the
pellet is reported `not_seated`), or it never left the fingers: a pellet that tilted in
the pipe's mouth wedges across the opened fingers and goes up with them (a soak's did,
and fell later 8 cm from its pipe). Open fingers feel nothing, so the cell closes them:
closed on the pellet, the pipe or pocket is free again, the pellet is the one in hand
(`still_holding`), and the next cycle sets it back down in the pick area
(`trees/setdown.py`) to be picked again. Closed on nothing, they open again and the
pellet is reported `not_seated`.
"""

from __future__ import annotations

from collections.abc import Callable

import py_trees
from py_trees.blackboard import Client

from cell.config import CellConfig
from trees import board
from trees.common import Compute, Condition, release_width
from trees.motion import Gripper
from trees.perceive import Seat
from trees.plan import tracks_of


def _in_hand(unmark: Callable[[Client], None]) -> Callable[[Client], str | None]:
    def fn(bb: Client) -> str | None:
        unmark(bb)
        tracks_of(bb).back_in_hand()
        return "still_holding: the pellet let go stayed in the fingers: set down next cycle"

    return fn


def _not_seated(bb: Client) -> str | None:
    error = board.ERROR.get(bb, None)
    return f"not_seated: {error.message if error is not None else 'the seat check failed'}"


def checked(cfg: CellConfig, check: Seat, unmark: Callable[[Client], None],
            marks: tuple[board.Key, ...]) -> py_trees.behaviour.Behaviour:
    """The seat check; when it fails, the fingers felt, and `not_seated` or `still_holding`.

    `unmark` frees the place again (`marks`: the keys it writes) when the pellet is found
    still in the fingers.
    """
    return py_trees.composites.Selector("SeatedOrNot", memory=True, children=[
        check,
        py_trees.composites.Sequence("NotSeated", memory=True, children=[
            Gripper("FeelTheFingers", "close"),
            py_trees.composites.Selector("FingersEmpty", memory=True, children=[
                Condition("NothingInThem", lambda bb: not board.HOLDING.get(bb, False),
                          reads=(board.HOLDING,)),
                Compute("BackInHand", _in_hand(unmark), reads=(board.TRACKS, *marks),
                        writes=(board.TRACKS, *marks)),
            ]),
            Gripper("OpenAgain", "open", width=release_width(cfg)),
            Compute("NotSeatedError", _not_seated, reads=(board.ERROR,)),
        ]),
    ])
