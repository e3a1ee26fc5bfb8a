"""`cell monitor` on a real loopback bus: whole JSON lines, and a view that fits the terminal."""

from __future__ import annotations

import io
import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import zenoh
from rich.console import Console

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.session import open_session
from cell.cli.monitor import Cells, View
from cell.cli.monitor import main as monitor_main
from cell.cli.treeview import count, fit_tree, running_branch
from cell.config import BusSection, CellConfig, load_config
from tests.e2e.conftest import free_port
from trees.control import tree_dict
from trees.factory import create_root

CELL = "mon"
TIMEOUT_S = 10.0


class Lines(io.StringIO):
    """A file the monitor writes to (not a terminal), read as lines when they come."""

    def __init__(self) -> None:
        super().__init__()
        self.changed = threading.Condition()

    def write(self, s: str) -> int:
        with self.changed:
            n = super().write(s)
            self.changed.notify_all()
        return n

    def lines(self) -> list[str]:
        return self.getvalue().splitlines()


@contextmanager
def cell_bus() -> Iterator[tuple[zenoh.Session, CellConfig]]:
    """The first peer of a fresh loopback bus, and the config a monitor joins it with."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(None, [f"cell.id={json.dumps(CELL)}",
                             f"bus.listen={json.dumps([endpoint])}"])
    with open_session(cfg.bus, listen=True) as session:
        yield session, cfg


def matched(pub: zenoh.Publisher) -> None:
    seen = threading.Event()
    listener = pub.declare_matching_listener(lambda s: seen.set() if s.matching else None)
    if pub.matching_status.matching:
        seen.set()
    assert seen.wait(TIMEOUT_S), "the monitor never subscribed"
    listener.undeclare()


def test_raw_prints_each_sample_as_one_whole_json_line() -> None:
    long_event = {"stamp": 1.0, "kind": "perceived", "pellets": [
        {"state": "sleeping", "position": [0.001 * i, 0.0, 0.01]} for i in range(400)]}
    assert len(encode(long_event)) > 10_000  # far past any terminal's width
    for raw in (True, False):  # not on a terminal the live view prints the same lines
        out, stop = Lines(), threading.Event()
        with cell_bus() as (session, cfg):
            pub = session.declare_publisher(keys.key(CELL, keys.EVENTS), encoding=JSON)
            frames = session.declare_publisher(keys.key(CELL, keys.CAMERA_IMAGE))
            monitor = threading.Thread(target=monitor_main, args=(cfg, stop),
                                       kwargs={"raw": raw, "out": out})
            monitor.start()
            try:
                matched(pub)
                matched(frames)
                pub.put(encode(long_event))
                frames.put(bytes(64 * 48 * 3), attachment=encode({"frame_id": 7}))
                with out.changed:
                    assert out.changed.wait_for(lambda o=out: len(o.lines()) >= 2, TIMEOUT_S), \
                        [line[:200] for line in out.lines()]
            finally:
                stop.set()
                monitor.join(TIMEOUT_S)
        event, frame = (json.loads(line) for line in out.lines()[:2])
        assert event["key"] == keys.key(CELL, keys.EVENTS)
        assert event["payload"] == long_event and event["encoding"] == JSON
        assert frame["bytes"] == 64 * 48 * 3 and frame["attachment"] == {"frame_id": 7}


def running_tree() -> dict[str, Any]:
    """The configured tree as a snapshot has it, running deep in the pick (DescendHover)."""
    tree = tree_dict(create_root(load_config(None, [])))

    def run(node: dict[str, Any], name: str) -> bool:
        if node["name"] == name:
            node["status"], node["feedback"] = "RUNNING", "waiting for robot/move"
            return True
        for i, child in enumerate(node.get("children", [])):
            if run(child, name):
                node["status"] = "RUNNING"
                for done in node["children"][:i]:
                    done["status"] = "SUCCESS"
                return True
        return False

    assert run(tree, "DescendHover")
    return tree


def test_the_running_branch_fits_in_any_number_of_rows() -> None:
    tree = running_tree()
    branch = [n["name"] for n in running_branch(tree)]
    assert len(branch) >= 10 and branch[-1] == "DescendHover"
    for rows in (len(branch), 24, 40, 200):
        lines = fit_tree(tree, rows)
        names = [line.node["name"] for line in lines]
        assert len(lines) <= rows
        assert [n for n in names if n in branch] == branch  # whole, in order
    assert len(fit_tree(tree, 200)) == count(tree)  # room for all: all of it
    assert [line.node["name"] for line in fit_tree(tree, 5)] == branch[-5:]  # the tip


def test_the_view_shows_the_running_branch_and_the_events_in_40_rows() -> None:
    tree = running_tree()
    assert count(tree) >= 78
    view, got = View(), threading.Condition()
    n_events = 30

    def on_sample(sample: zenoh.Sample) -> None:
        view.on_sample(sample)
        with got:
            got.notify_all()

    with cell_bus() as (session, cfg), \
            open_session(BusSection(listen=[], connect=cfg.bus.listen)) as monitor:
        monitor.declare_subscriber(keys.key(CELL, "**"), on_sample)
        snapshots = session.declare_publisher(keys.key(CELL, keys.TREE_SNAPSHOT), encoding=JSON)
        events = session.declare_publisher(keys.key(CELL, keys.EVENTS), encoding=JSON)
        matched(snapshots)
        snapshots.put(encode({"tick": 9, "status": "RUNNING", "halted": False, "tree": tree,
                              "text": "(the whole tree as text)"}))
        for i in range(n_events):
            events.put(encode({"stamp": 1.0, "kind": f"step{i}", "track": i}))
        with got:
            assert got.wait_for(lambda: view.tree is not None and len(view.events) == n_events,
                                TIMEOUT_S)
    for width, height in ((100, 40), (80, 40), (120, 60)):
        console = Console(file=io.StringIO(), width=width, height=height, color_system=None)
        console.print(view.render(height))
        screen = console.file.getvalue().splitlines()  # type: ignore[attr-defined]
        text = "\n".join(screen)
        assert len(screen) <= height, (width, height, len(screen))
        for name in [n["name"] for n in running_branch(tree)]:
            assert name in text, (name, width, height)
        assert "waiting for robot/move" in text or width < 100
        assert "events (newest first)" in text and f"step{n_events - 1}" in text


def test_without_an_id_the_monitor_shows_every_cell_it_sees() -> None:
    cells, got = Cells("on a test bus"), threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        cells.on_sample(sample)
        with got:
            got.notify_all()

    with cell_bus() as (session, cfg), \
            open_session(BusSection(listen=[], connect=cfg.bus.listen)) as monitor:
        monitor.declare_subscriber(keys.key("*", "**"), on_sample)
        pubs = {c: session.declare_publisher(keys.key(c, keys.METRICS), encoding=JSON)
                for c in ("a", "b")}
        for pub in pubs.values():
            matched(pub)
        pubs["a"].put(encode({"placed": 1, "present": 4}))
        pubs["b"].put(encode({"placed": 3, "present": 5}))
        with got:
            assert got.wait_for(lambda: {"a", "b"} <= set(cells.views), TIMEOUT_S)
    console = Console(file=io.StringIO(), width=120, height=40, color_system=None)
    console.print(cells.render(40))
    text = console.file.getvalue()  # type: ignore[attr-defined]
    assert "2 cells" in text and "cell a: placed 1/4" in text and "cell b: placed 3/5" in text
    assert cells.view("robot/state") is None  # not a cell's key
