"""The tree factory: the whole pick cycle from config (`cell tree --render` prints it)."""

from __future__ import annotations

from typing import Any

import py_trees
from py_trees.blackboard import Client

from cell.config import CellConfig
from trees import board, changeover, look, pick, placement, plan, setdown
from trees.calibrate import Calibrate
from trees.common import Compute, Condition
from trees.loop import EstopTolerant, UntilClear, WaitForPeers
from trees.motion import Gripper, Moves, TryMoves


def _home(cfg: CellConfig) -> Any:
    return lambda bb: [{"joints": list(cfg.robot.home)}]


RECOVER_UP = 0.05  # m straight up before going home after a refused move


def _up(cfg: CellConfig) -> Any:
    top = cfg.robot.workspace.max[2]

    def fn(bb: Client) -> list[dict[str, Any]]:
        tcp = board.ROBOT_STATE.read(bb)["tcp"]
        return [{"pose": [tcp[0], tcp[1], min(tcp[2] + RECOVER_UP, top), *tcp[3:7]],
                 "linear": True}]

    return fn


def _recover(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """After a cycle failed on a refused move: home first (a new start), else nothing."""
    return py_trees.composites.Selector("Recover", memory=True, children=[
        Condition("NothingRefused", lambda bb: not board.REFUSED.get(bb, False),
                  reads=(board.REFUSED,)),
        py_trees.composites.Sequence("HomeFirst", memory=True, children=[
            # straight up first, out of whatever the fingers are around (a pellet on the
            # pedestal, in a pocket); where that is refused too, home all the same
            py_trees.decorators.FailureIsSuccess(
                "UpIfItCan", TryMoves("RecoverUp", _up(cfg), reads=(board.ROBOT_STATE,))),
            Moves("RecoverHome", _home(cfg)),
            Compute("Recovered", lambda bb: board.REFUSED.write(bb, False),
                    writes=(board.REFUSED,)),
        ]),
    ])


def _clear_or_stuck(bb: Client) -> bool:
    return board.CLEAR.get(bb, False) or board.STUCK.get(bb, False)


def _pick_planned(bb: Client) -> bool:
    """A push-only plan whose push failed must fail the cycle, not fall through to a pick."""
    return not board.PICK.read(bb).push_only


def create_cycle(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """One pick cycle: look (capture → segment → pose, or the kept look) → plan → push → pick →
    change over → place."""
    place: py_trees.behaviour.Behaviour = py_trees.composites.Sequence(
        "ChangeOverAndPlace", memory=True, children=[
            # only where the placement needs it upright (grid, hole; the bin takes any grasp)
            *([changeover.create(cfg)] if placement.needs_upright(cfg) else []),
            # named "Place" whatever the placement: the run report's stage of its time
            py_trees.composites.Sequence("Place", memory=True, children=[placement.create(cfg)]),
            plan.Verify("Verify", cfg),
            look.KeepLook("KeepLook", cfg),
        ])
    if placement.needs_upright(cfg):
        # a pellet gripped by its end faces cannot be stood up: set aside, picked again
        place = py_trees.composites.Selector("PlaceOrSetAside", memory=True,
                                             children=[setdown.aside(cfg), place])
    work = py_trees.composites.Sequence(
        "PickAndPlace",
        memory=True,
        children=[
            Condition("PickPlanned", _pick_planned, reads=(board.PICK,)),
            # what the placement does with nothing in hand (the grid: a view of its tray)
            *([ready] if (ready := placement.ready(cfg)) is not None else []),
            pick.create(cfg),
            place,
        ],
    )
    act = py_trees.composites.Selector(
        "PickOrDone",
        memory=True,
        children=[
            Condition("ClearOrStuck", _clear_or_stuck, reads=(board.CLEAR, board.STUCK)),
            pick.create_push_only(cfg),
            work,
        ],
    )
    room, room_keys = placement.has_room(cfg)
    full = py_trees.composites.Sequence("PlacementFull", memory=True, children=[
        Condition("NoRoom", lambda bb: not room(bb), reads=room_keys),
        # a new look at what is left, so the report counts those pellets as it saw them
        look.ForgetKeptLook("NewLookAtTheRest", cfg),
        look.create(cfg),
        plan.TrackPellets("TrackTheRest", cfg),
        plan.MarkFull("MarkFull", cfg),
    ])
    return py_trees.composites.Sequence(
        "Cycle",
        memory=True,
        children=[
            WaitForPeers("Peers", ["driver", "perception"], cfg.tree.timeout_s),
            _recover(cfg),
            # a pellet still in hand (a cycle failed after its pick, a restarted controller)
            # goes back into the pick area, not dropped by the next pick's open
            setdown.create(cfg),
            # before a look and a pick: a full placement ends the job, with nothing in hand
            py_trees.composites.Selector("FullOrOn", memory=True, children=[
                full,
                py_trees.composites.Sequence("LookPlanAct", memory=True, children=[
                    look.create(cfg),
                    plan.create(cfg),
                    # a doubtful target in a cluster: a look from the side view, plan again
                    *([look.confirm(cfg, lambda: plan.create(cfg))] if cfg.tree.confirm_clustered
                      else []),
                    act,
                ]),
            ]),
        ],
    )


def create_root(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The cell's tree: calibrate once, then cycles until the pick area is clear."""
    return py_trees.composites.Sequence(
        "Cell",
        memory=True,
        children=[
            WaitForPeers("DriverUp", ["driver"], cfg.tree.timeout_s),
            # open, unless something is held: the first cycle sets that down
            py_trees.composites.Selector("OpenUnlessHolding", memory=True, children=[
                setdown.KnowsHolding("HoldingAtStart", cfg.tree.timeout_s),
                EstopTolerant(Gripper("OpenAtStart", "open")),
            ]),
            EstopTolerant(Moves("Home", _home(cfg))),
            Calibrate("Calibrate"),
            UntilClear("UntilClear", create_cycle(cfg), cfg.tree.retries),
            EstopTolerant(Moves("HomeAtEnd", _home(cfg))),
        ],
    )
