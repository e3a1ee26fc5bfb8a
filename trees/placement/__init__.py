"""Placement subtrees, chosen by `placement.mode`; `placement.custom` plugs in your own.

A placement factory is `create(cfg: CellConfig) -> py_trees.behaviour.Behaviour`. It starts
with the pellet held at transit height and must end with the gripper open and empty. A
placement declares the grasp it needs (`needs_upright`): grid and hole need the pellet
upright, so lying pellets go through the change-over first; the bin takes any grasp
(unless `placement.bin.upright`). Name your own with `placement.custom =
"package.module:create"`; it gets upright pellets unless the factory has an attribute
`needs_upright = False`.

Part of the controller (`trees`), under the same rules: the station layout comes from
`cell.stations`, never from the sim.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

import py_trees
from py_trees.blackboard import Client

from cell.config import CellConfig

Factory = Callable[[CellConfig], py_trees.behaviour.Behaviour]


def factories() -> dict[str, Factory]:
    """The built-in placement subtrees by mode."""
    from trees.placement.bin import create as bin_create
    from trees.placement.grid import create as grid_create
    from trees.placement.hole import create as hole_create

    return {"bin": bin_create, "grid": grid_create, "hole": hole_create}


def load_custom(spec: str) -> Factory:
    """Import `package.module:factory`; errors name the config field."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"placement.custom: expected 'package.module:factory', got {spec!r}")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"placement.custom: cannot load {spec!r}: {exc}") from exc
    if not callable(factory):
        raise ValueError(f"placement.custom: {spec!r} is not callable")
    return factory


def needs_upright(cfg: CellConfig) -> bool:
    """Whether the configured placement needs the pellet held upright (the change-over)."""
    if cfg.placement.custom:
        return bool(getattr(load_custom(cfg.placement.custom), "needs_upright", True))
    if cfg.placement.mode == "bin":
        return cfg.placement.bin.upright
    return True


RoomFn = Callable[[Client], bool]  # blackboard -> the placement can take one more pellet


def has_room(cfg: CellConfig) -> tuple[RoomFn, tuple[str, ...]]:
    """Whether the placement can take one more pellet, and the blackboard keys that says.

    Grid pockets and plate pipes are counted from what the placement filled; the bin never
    fills. A custom factory may carry `has_room(bb) -> bool` and `room_keys` (paths).
    """
    if cfg.placement.custom:
        factory = load_custom(cfg.placement.custom)
        room = getattr(factory, "has_room", None)
        return (room, tuple(getattr(factory, "room_keys", ()))) if room else (_always, ())
    if cfg.placement.mode == "grid":
        from trees.placement.grid import FILLED

        total = cfg.placement.grid.rows * cfg.placement.grid.cols
        return (lambda bb: len(FILLED.get(bb, [])) < total), (FILLED.path,)
    if cfg.placement.mode == "hole":
        from cell.stations import hole_plate
        from trees.placement.hole import HOLES_USED

        pipes = hole_plate(cfg).count
        return (lambda bb: len(HOLES_USED.get(bb, [])) < pipes), (HOLES_USED.path,)
    return _always, ()


def _always(bb: Client) -> bool:
    return True


def ready(cfg: CellConfig) -> py_trees.behaviour.Behaviour | None:
    """What the placement does before a pick, with nothing in hand (None: nothing).

    The grid looks at its tray there when it has no view of it yet, the hole placement at
    its plate and the next pipe: a view taken with an upright pellet in hand turns the
    tool about the pellet's axis, which creeps it over in the fingers (the first pellet of
    test_grid then tipped out of its corner pocket, one of the full-plate test jammed).
    """
    if cfg.placement.custom or cfg.placement.mode == "bin":
        return None
    if cfg.placement.mode == "hole":
        from trees.placement.hole import know_the_hole

        return know_the_hole(cfg)
    from trees.placement.grid import know_the_tray

    return know_the_tray(cfg)


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The placement subtree the config names."""
    if cfg.placement.custom:
        return load_custom(cfg.placement.custom)(cfg)
    return factories()[cfg.placement.mode](cfg)
