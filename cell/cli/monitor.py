"""`cell monitor`: a live terminal view of the cell built only from Zenoh subscriptions."""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Any

import zenoh
from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from cell.bus import keys
from cell.bus.session import open_session, track_alive
from cell.config import CellConfig

MAX_TEXT = 300


def describe(sample: zenoh.Sample) -> str:
    """One line for a sample: JSON payloads shortened, binary ones by size."""
    data = sample.payload.to_bytes()
    try:
        text = json.dumps(json.loads(data), separators=(",", ":"))
    except (UnicodeDecodeError, ValueError):
        text = f"<{len(data)} bytes>"
    if len(text) > MAX_TEXT:
        text = text[:MAX_TEXT] + "…"
    return f"{sample.key_expr} {text}"


class View:
    """The latest of everything the monitor shows (filled from zenoh callbacks)."""

    def __init__(self, where: str = "") -> None:
        self.where = where  # the cell and the endpoint watched, for the "nobody here" hint
        self.lock = threading.Lock()
        self.tree = "(no tree snapshot yet)"
        self.status = "?"
        self.halted = False
        self.state: dict[str, Any] = {}
        self.metrics: dict[str, Any] = {}
        self.events: deque[str] = deque(maxlen=12)
        self.alive: set[str] = set()

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Route one sample by key."""
        key = str(sample.key_expr)
        try:
            data = json.loads(sample.payload.to_bytes())
        except (UnicodeDecodeError, ValueError):
            return
        with self.lock:
            if key.endswith(keys.TREE_SNAPSHOT):
                self.tree, self.status = data.get("text", ""), data.get("status", "?")
                self.halted = bool(data.get("halted"))
            elif key.endswith(keys.ROBOT_STATE):
                self.state = data
            elif key.endswith(keys.METRICS):
                self.metrics = data
            elif key.endswith(keys.EVENTS):
                stamp = time.strftime("%H:%M:%S", time.localtime(data.get("stamp", time.time())))
                skip = ("stamp", "sim_time", "kind", "path", "reasons", "pellets", "tracks")
                extra = {k: v for k, v in data.items() if k not in skip}
                if isinstance(data.get("pellets"), list):
                    extra["pellets"] = len(data["pellets"])
                self.events.appendleft(f"{stamp} {data.get('kind')} {json.dumps(extra)[:120]}")

    def on_alive(self, sample: zenoh.Sample, prefix: str) -> None:
        """Track liveliness tokens."""
        with self.lock:
            track_alive(self.alive, sample, prefix)

    def render(self) -> Group:
        """The screen."""
        with self.lock:
            m, s = dict(self.metrics), dict(self.state)
            head = Table.grid(padding=(0, 2))
            head.add_row(
                f"[bold]tree[/] {self.status}"
                + ("  [red bold]HALTED (e-stop)[/]" if self.halted else ""),
                f"[bold]placed[/] {m.get('placed', 0)}/{m.get('present', '?')}",
                f"failed {m.get('failed', 0)}  skipped {m.get('skipped', 0)}",
                f"retries {m.get('retries', 0)}",
                f"sim {m.get('sim_time_s', 0)} s",
            )
            grip = s.get("gripper", {})
            robot = Text(
                f"mode {s.get('mode', '?')}  tcp {[round(v, 3) for v in s.get('tcp', [])[:3]]}  "
                f"gripper {grip.get('width', 0):.3f} m "
                f"{'holding' if grip.get('holding') else 'empty'}"
            )
            peers = Text("peers: " + ", ".join(sorted(self.alive)) if self.alive else
                         f"peers: none — no cell is alive {self.where}; is `cell run` running "
                         "there (or another cell.id / bus.connect meant)?")
            return Group(
                head,
                robot,
                peers,
                Panel(Text(self.tree), title="behaviour tree"),
                Panel(Text("\n".join(self.events) or "(no events yet)"), title="events"),
            )


def main(
    cfg: CellConfig,
    stop: threading.Event,
    key: str = "**",
    duration: float = 0.0,
    raw: bool = False,
) -> int:
    """Live view (or, with `raw`, one line per sample) until stopped."""
    console = Console()
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    prefix = keys.key(cfg.cell.id, f"{keys.ALIVE}/")
    with open_session(cfg.bus, listen=False, role="monitor") as session:
        if raw:
            sub = session.declare_subscriber(keys.key(cfg.cell.id, key))
            while not stop.is_set() and time.monotonic() < deadline:
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.01)
                    continue
                console.print(describe(sample), markup=False, highlight=False)
            return 0
        endpoints = ", ".join(cfg.bus.connect or cfg.bus.listen)
        view = View(f"as cell {cfg.cell.id!r} on {endpoints}")
        session.declare_subscriber(keys.key(cfg.cell.id, "**"), view.on_sample)
        session.liveliness().declare_subscriber(
            prefix + "**", lambda s: view.on_alive(s, prefix), history=True
        )
        with Live(view.render(), console=console, refresh_per_second=4, screen=False) as live:
            while not stop.is_set() and time.monotonic() < deadline:
                live.update(view.render())
                time.sleep(0.25)
    return 0
