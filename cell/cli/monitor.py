"""`cell monitor`: a live terminal view of the cell built only from Zenoh subscriptions.

The view is cut to the terminal, not the other way round: the head, the robot and the
peers take a row each, the events panel the newest events that fit a quarter of the
screen, and the tree what is left, fitted by `cell.cli.treeview` so that the running
branch is always whole in it. `--raw` (and any output that is not a terminal, such as a
pipe to a file) prints one JSON object per sample and per line instead, never cut to a
width: a live view has no meaning in a file.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from collections import deque
from typing import Any, TextIO

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.text import Text

from cell.bus import keys
from cell.bus.session import open_session, track_alive
from cell.cli.treeview import TreeLine, fit_tree
from cell.config import CellConfig

logger = logging.getLogger(__name__)

HEAD_ROWS = 3  # the counts, the robot, the peers
PANEL_BORDER = 2  # a panel's top and bottom rows
EVENTS_KEPT = 50
STATUS_STYLE = {"RUNNING": "bold yellow", "SUCCESS": "green", "FAILURE": "bold red",
                "INVALID": "dim"}


def _body(data: bytes) -> tuple[str, Any]:
    """("payload", the JSON) for a JSON document, else ("bytes", its size)."""
    try:
        return "payload", json.loads(data)
    except (UnicodeDecodeError, ValueError):
        return "bytes", len(data)


def raw_line(sample: zenoh.Sample) -> str:
    """One sample as one line of JSON: key, kind, encoding, payload (or its size), attachment."""
    kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
    out: dict[str, Any] = {"key": str(sample.key_expr), "kind": kind,
                           "encoding": str(sample.encoding), "received": round(time.time(), 6)}
    name, value = _body(sample.payload.to_bytes())
    out[name] = value
    if sample.attachment is not None:
        name, value = _body(sample.attachment.to_bytes())
        out["attachment" if name == "payload" else "attachment_bytes"] = value
    return json.dumps(out, separators=(",", ":"), ensure_ascii=False)


class View:
    """The latest of everything the monitor shows (filled from zenoh callbacks)."""

    def __init__(self, where: str = "") -> None:
        self.where = where  # the cell and the endpoint watched, for the "nobody here" hint
        self.lock = threading.Lock()
        self.tree: dict[str, Any] | None = None
        self.tree_text = "(no tree snapshot yet)"
        self.status = "?"
        self.halted = False
        self.state: dict[str, Any] = {}
        self.metrics: dict[str, Any] = {}
        self.events: deque[str] = deque(maxlen=EVENTS_KEPT)
        self.alive: set[str] = set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Route one sample by key."""
        key = str(sample.key_expr)
        try:
            data = json.loads(sample.payload.to_bytes())
        except (UnicodeDecodeError, ValueError):
            return
        if not isinstance(data, dict):
            return
        with self.lock:
            if key.endswith(keys.TREE_SNAPSHOT):
                tree = data.get("tree")
                self.tree = tree if isinstance(tree, dict) else None
                self.tree_text = str(data.get("text", ""))
                self.status = str(data.get("status", "?"))
                self.halted = bool(data.get("halted"))
            elif key.endswith(keys.ROBOT_STATE):
                self.state = data
            elif key.endswith(keys.METRICS):
                self.metrics = data
            elif key.endswith(keys.EVENTS):
                self.events.appendleft(event_line(data))

    def on_alive(self, sample: zenoh.Sample, prefix: str) -> None:
        """Track liveliness tokens."""
        with self.lock:
            track_alive(self.alive, sample, prefix)

    def summary(self) -> str:
        """The cell in one row: placed of present, the arm's mode, the peers alive."""
        with self.lock:
            m = self.metrics
            return (f"placed {m.get('placed', 0)}/{m.get('present', '?')}  failed "
                    f"{m.get('failed', 0)}  mode {self.state.get('mode', '?')}  tree "
                    f"{self.status}  peers {', '.join(sorted(self.alive)) or 'none'}")

    def render(self, height: int = 40) -> Group:
        """The screen, in at most `height` rows."""
        with self.lock:
            m, s = dict(self.metrics), dict(self.state)
            head = Text.from_markup(
                f"[bold]tree[/] {self.status}"
                + ("  [red bold]HALTED (e-stop)[/]" if self.halted else "")
                + f"  [bold]placed[/] {m.get('placed', 0)}/{m.get('present', '?')}"
                f"  failed {m.get('failed', 0)}  skipped {m.get('skipped', 0)}"
                f"  retries {m.get('retries', 0)}  sim {m.get('sim_time_s', 0)} s")
            head.no_wrap, head.overflow = True, "ellipsis"
            grip = s.get("gripper", {})
            robot = _row(
                f"mode {s.get('mode', '?')}  tcp {[round(v, 3) for v in s.get('tcp', [])[:3]]}  "
                f"gripper {grip.get('width', 0):.3f} m "
                f"{'holding' if grip.get('holding') else 'empty'}"
            )
            peers = _row("peers: " + ", ".join(sorted(self.alive)) if self.alive else
                         f"peers: none — no cell is alive {self.where}; is `cell run` running "
                         "there (or another cell.id / bus.connect meant)?")
            free = max(height - HEAD_ROWS - 2 * PANEL_BORDER - 1, 2)
            n_events = max(1, min(len(self.events), free // 4))
            events = Text("\n").join(_row(e) for e in list(self.events)[:n_events]) \
                if self.events else _row("(no events yet)")
            tree = self._tree(max(free - n_events, 1))
            return Group(
                head,
                robot,
                peers,
                Panel(tree, title="behaviour tree (running branch)"),
                Panel(events, title="events (newest first)"),
            )

    def _tree(self, rows: int) -> Text:
        if self.tree is None:
            return Text("\n".join(self.tree_text.splitlines()[:rows]), no_wrap=True,
                        overflow="ellipsis")
        return Text("\n").join(_tree_row(line) for line in fit_tree(self.tree, rows))


def _row(text: str, style: str = "") -> Text:
    """One row that never wraps (cut with … at the panel's width)."""
    return Text(text, style=style, no_wrap=True, overflow="ellipsis")


def _tree_row(line: TreeLine) -> Text:
    return _row(line.text(), STATUS_STYLE.get(line.status, ""))


def event_line(data: dict[str, Any]) -> str:
    """An event as one line of the events panel: time, kind, its short fields."""
    stamp = time.strftime("%H:%M:%S", time.localtime(data.get("stamp", time.time())))
    skip = ("stamp", "sim_time", "kind", "path", "reasons", "pellets", "tracks", "plan",
            "breakdown_s")
    extra = {k: v for k, v in data.items() if k not in skip}
    if isinstance(data.get("pellets"), list):
        extra["pellets"] = len(data["pellets"])
    return f"{stamp} {data.get('kind')} {json.dumps(extra)}"


def print_raw(session: zenoh.Session, key: str, stop: threading.Event, deadline: float,
              out: TextIO) -> int:
    """One JSON line per sample on `out`, whole, until stopped or the deadline."""
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    sub = session.declare_subscriber(key, lambda s: lines.put(raw_line(s)))
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=min(0.2, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                continue
            out.write(line + "\n")
            out.flush()
    finally:
        sub.undeclare()
    return 0


class Cells:
    """A View per cell seen on the bus (`cell/<id>/...`), made as its first sample comes."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.lock = threading.Lock()
        self.views: dict[str, View] = {}

    def view(self, key: str) -> tuple[str, View] | None:
        """The cell id of a key and its view (None for a key outside `cell/<id>/`)."""
        parts = key.split("/", 2)
        if len(parts) < 3 or parts[0] != "cell":
            return None
        with self.lock:
            if parts[1] not in self.views:
                self.views[parts[1]] = View(self.where)
            return parts[1], self.views[parts[1]]

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Route a sample to its cell's view."""
        found = self.view(str(sample.key_expr))
        if found is not None:
            found[1].on_sample(sample)

    def on_alive(self, sample: zenoh.Sample) -> None:
        """Route a liveliness change to its cell's view."""
        found = self.view(str(sample.key_expr))
        if found is not None:
            found[1].on_alive(sample, keys.key(found[0], f"{keys.ALIVE}/"))

    def render(self, height: int = 40) -> Group:
        """One cell: its whole view. Several: a row each, then the first one's view."""
        with self.lock:
            views = sorted(self.views.items())
        if not views:
            return View(self.where).render(height)
        if len(views) == 1:
            return views[0][1].render(height)
        rows = [_row(f"cell {cell_id}: " + view.summary()) for cell_id, view in views]
        first, view = views[0]
        return Group(Text.from_markup(f"[bold]{len(views)} cells[/] (below: {first}; "
                                      "--cell ID for another)"), *rows,
                     view.render(max(height - len(rows) - 1, HEAD_ROWS + 6)))


def main(
    cfg: CellConfig,
    stop: threading.Event,
    key: str = "**",
    duration: float = 0.0,
    raw: bool = False,
    out: TextIO | None = None,
    cell: str | None = None,
) -> int:
    """Live view (or, with `raw` or not on a terminal, one JSON line per sample) until stopped.

    `cell`: watch that cell only; None: every cell on the bus.
    """
    stream = out if out is not None else sys.stdout
    console = Console(file=stream)
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    if not raw and not console.is_terminal:
        logger.info("output is not a terminal: one JSON line per sample (as --raw)")
        raw = True
    watched = cell or "*"
    with open_session(cfg.bus, listen=False, role="monitor") as session:
        if raw:
            return print_raw(session, keys.key(watched, key), stop, deadline, stream)
        endpoints = ", ".join(cfg.bus.connect or cfg.bus.listen)
        cells = Cells(f"{'as cell ' + repr(cell) if cell else ''} on {endpoints}")
        session.declare_subscriber(keys.key(watched, "**"), cells.on_sample)
        session.liveliness().declare_subscriber(keys.key(watched, f"{keys.ALIVE}/**"),
                                                cells.on_alive, history=True)
        with Live(cells.render(console.size.height), console=console, refresh_per_second=4,
                  screen=False) as live:
            while not stop.is_set() and time.monotonic() < deadline:
                live.update(cells.render(console.size.height))
                stop.wait(0.25)
    return 0
