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


def create(cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    """The placement subtree the config names."""
    if cfg.placement.custom:
        return load_custom(cfg.placement.custom)(cfg)
    return factories()[cfg.placement.mode](cfg)
