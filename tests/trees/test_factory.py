"""The whole tree from config, its snapshot form, and `cell tree --render`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import py_trees
import pytest

from cell.config import CellConfig
from trees import placement
from trees.control import tree_dict
from trees.factory import create_root
from trees.placement import load_custom

ROOT = Path(__file__).resolve().parents[2]
CUSTOM = "tests.trees.custom_placement:create"


def cell_tree(*args: str) -> subprocess.CompletedProcess[str]:
    """Run `cell tree ARGS` from the repository root."""
    return subprocess.run(
        [sys.executable, "-m", "cell.cli", "tree", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize("mode", ["bin", "grid", "hole"])
def test_create_root_builds_the_cell_tree_for_every_mode(mode: str) -> None:
    cfg = CellConfig.model_validate({"placement": {"mode": mode}})
    root = create_root(cfg)
    subtree = placement.create(cfg).name
    names = [b.name for b in root.iterate()]
    assert root.name == "Cell"
    assert subtree in names
    assert isinstance(root, py_trees.composites.Sequence)


@pytest.mark.parametrize(
    ("sets", "changeover"),
    [({"placement": {"mode": "bin"}}, False),
     ({"placement": {"mode": "bin", "bin": {"upright": True}}}, True),
     ({"placement": {"mode": "grid"}}, True),
     ({"placement": {"mode": "hole"}}, True),
     ({"placement": {"custom": CUSTOM}}, True),
     ({"placement": {"custom": "tests.trees.custom_placement:drop_as_held"}}, False)],
)
def test_the_change_over_is_in_the_tree_only_where_the_placement_needs_upright(
    sets: dict[str, Any], changeover: bool
) -> None:
    cfg = CellConfig.model_validate(sets)
    names = {b.name for b in create_root(cfg).iterate()}
    assert placement.needs_upright(cfg) is changeover
    assert ("ChangeOver" in names) is changeover


@pytest.mark.parametrize("mode", ["bin", "grid", "hole"])
def test_grid_and_hole_look_at_their_station_before_the_pick_with_nothing_in_hand(
    mode: str
) -> None:
    cfg = CellConfig.model_validate({"placement": {"mode": mode}})
    work = next(b for b in create_root(cfg).iterate() if b.name == "PickAndPlace")
    names = [c.name for c in work.children]
    look = {"bin": None, "grid": "KnowTheTray", "hole": "KnowTheHole"}[mode]
    assert names[0] == "PickPlanned"
    assert names[1] == look if look else names[1] == "Pick", names
    assert look not in names[2:]  # in the placement only as the fallback


def test_the_snapshot_tree_is_plain_data() -> None:
    node = tree_dict(create_root(CellConfig()))
    json.dumps(node)
    assert set(node) == {"name", "type", "status", "feedback", "children"}
    assert node["name"] == "Cell" and node["type"] == "Sequence" and node["status"] == "INVALID"

    def leaves(n: dict[str, Any]) -> list[dict[str, Any]]:
        return [x for c in n.get("children", []) for x in leaves(c)] if "children" in n else [n]

    assert all("children" not in leaf for leaf in leaves(node))
    assert {"Moves", "Gripper", "Capture", "Detect", "TakePick", "UntilClear"} <= {
        n["type"] for n in _walk(node)
    }


def _walk(node: dict[str, Any]) -> list[dict[str, Any]]:
    return [node, *[x for c in node.get("children", []) for x in _walk(c)]]


def test_cell_tree_render_prints_text_and_dot() -> None:
    out = cell_tree("--render", "--set", f"placement.custom={json.dumps(CUSTOM)}")
    assert out.returncode == 0, out.stderr
    text, _, dot = out.stdout.partition("digraph")
    assert text.splitlines()[0].endswith("Cell")
    assert "LowerIntoBin" in text and "UntilClear" in text
    assert dot.strip().endswith("}")
    assert "LowerIntoBin" in dot and "Cell ->" in dot


def test_cell_tree_without_render_prints_only_text() -> None:
    out = cell_tree("--set", 'placement.mode="grid"')
    assert out.returncode == 0, out.stderr
    assert "digraph" not in out.stdout
    assert "UntilClear" in out.stdout


def test_load_custom_returns_the_factory() -> None:
    from tests.trees import custom_placement

    assert load_custom(CUSTOM) is custom_placement.create


@pytest.mark.parametrize(
    ("spec", "says"),
    [("no_colon", "should match pattern"), ("nope.missing:create", "cannot load"),
     ("tests.trees.custom_placement:absent", "cannot load")],
)
def test_a_custom_placement_that_cannot_load_is_a_config_error(spec: str, says: str) -> None:
    out = cell_tree("--set", f"placement.custom={json.dumps(spec)}")
    assert out.returncode == 2
    assert "invalid configuration: placement.custom" in out.stderr and says in out.stderr


@pytest.mark.parametrize(("confirm", "side_looks"), [(True, 2), (True, 1), (False, 2)])
def test_a_doubtful_target_is_looked_at_from_the_side_before_the_pick(
    confirm: bool, side_looks: int
) -> None:
    cfg = CellConfig.model_validate({"tree": {"confirm_clustered": confirm,
                                              "side_looks": side_looks}})
    cycle = next(b for b in create_root(cfg).iterate() if b.name == "LookPlanAct")
    names = [c.name for c in cycle.children]
    side = ["ConfirmedOrLookFromTheSide"] if confirm else []
    assert names == ["Look", "Plan", *side, "PickOrDone"]
    decides = [[c.name for c in b.children] for b in cycle.iterate() if b.name == "Decide"]
    want = ["WantSideLook"] if confirm else []
    # each plan may ask for the next side look; the plan after the last never does (the
    # view is the last side view then), but it is the same subtree
    assert decides == [["MarkClear", *want, "TakePick", "Nudge", "MarkStuck"]] * (
        1 + side_looks if confirm else 1)
    again = [b.name for b in cycle.iterate() if b.name == "ConfirmedOrLookFromTheSideAgain"]
    assert len(again) == (1 if confirm and side_looks == 2 else 0)
