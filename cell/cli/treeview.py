"""A `tree/snapshot`'s tree cut to a number of rows, the running branch always in it.

The controller's tree has over a hundred nodes and ten levels, and a terminal has forty
rows for everything: printed whole, what runs (deep in the pick or the place) falls off
the bottom. So the running branch, root to tip, is shown first and whole; what is left
of the rows goes to the context of each of its levels, the siblings nearest the branch
first (the step just done, the one next), one ring at a time so that every level gets
some; then, when nothing runs, the tree top-down. A node some of whose children are
hidden says so on its own row (`[3 of 7]`, `[+7]` when none is shown), so hiding costs
no row.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

Node = dict[str, Any]  # a tree/snapshot node: name, type, status, feedback, children

RUNNING = "RUNNING"
GLYPH = {"RUNNING": "*", "SUCCESS": "✔", "FAILURE": "✕", "INVALID": "-"}


@dataclass(frozen=True)
class TreeLine:
    """One row of the fitted tree: a node and how many of its children are shown."""

    depth: int
    node: Node
    shown: int = 0  # children shown below it
    of: int = 0  # children it has

    @property
    def status(self) -> str:
        """The node's status (py_trees' value)."""
        return str(self.node.get("status", "INVALID"))

    def text(self) -> str:
        """The row as plain text."""
        out = f"{'  ' * self.depth}{GLYPH.get(self.status, '?')} {self.node.get('name', '?')}"
        if self.shown < self.of:
            out += f" [+{self.of}]" if not self.shown else f" [{self.shown} of {self.of}]"
        if self.status == RUNNING and self.node.get("feedback"):
            out += f" — {self.node['feedback']}"
        return out


def children(node: Node) -> list[Node]:
    """A node's children (none for a leaf)."""
    kids = node.get("children")
    return list(kids) if isinstance(kids, list) else []


def running_branch(tree: Node) -> list[Node]:
    """Root to the deepest running node (just the root when nothing runs)."""
    branch = [tree]
    while (nxt := next((c for c in children(branch[-1]) if c.get("status") == RUNNING),
                       None)) is not None:
        branch.append(nxt)
    return branch


def count(tree: Node) -> int:
    """Nodes in the tree."""
    return 1 + sum(count(c) for c in children(tree))


def _candidates(tree: Node, branch: list[Node]) -> Iterator[Node]:
    """Nodes to show after the branch, most wanted first."""
    # the branch's siblings, ring by ring: each level's nearest (done, then next) first
    rings = max((len(children(p)) for p in branch), default=0)
    for ring in range(1, rings + 1):
        for parent, on in zip(reversed(branch[:-1]), reversed(branch[1:]), strict=True):
            kids = children(parent)
            at = next(i for i, k in enumerate(kids) if k is on)
            for i in (at - ring, at + ring):
                if 0 <= i < len(kids):
                    yield kids[i]
    # then top-down, breadth first
    level = [tree]
    while level:
        nxt: list[Node] = []
        for node in level:
            yield node
            nxt.extend(children(node))
        level = nxt


def _render(tree: Node, shown: set[int]) -> list[TreeLine]:
    out: list[TreeLine] = []

    def walk(node: Node, depth: int) -> None:
        kids = children(node)
        visible = [k for k in kids if id(k) in shown]
        out.append(TreeLine(depth, node, len(visible), len(kids)))
        for kid in visible:
            walk(kid, depth + 1)

    walk(tree, 0)
    return out


def fit_tree(tree: Node, rows: int) -> list[TreeLine]:
    """The tree in at most `rows` rows: the running branch whole, then its context."""
    branch = running_branch(tree)
    shown = {id(n) for n in branch}
    lines = _render(tree, shown)
    if len(lines) > rows:  # not even the branch fits: its deepest part, where it runs
        return lines[-max(rows, 1):]
    for node in _candidates(tree, branch):
        if id(node) in shown:
            continue
        trial = shown | {id(node)}
        attempt = _render(tree, trial)
        # a node is shown only under a shown parent (every candidate's parent comes first)
        if len(attempt) <= rows and _reachable(tree, trial):
            shown, lines = trial, attempt
    return lines


def _reachable(tree: Node, shown: set[int]) -> bool:
    """Every shown node's parent is shown."""
    def ok(node: Node) -> bool:
        return all((id(k) not in shown or id(node) in shown) and ok(k) for k in children(node))
    return ok(tree)
