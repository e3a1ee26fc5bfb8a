"""`cell monitor`: a read-only subscriber that prints the cell's bus traffic."""

from __future__ import annotations

import json
import threading
import time

import zenoh
from rich.console import Console

from cell.bus import keys
from cell.bus.session import open_session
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


def main(cfg: CellConfig, stop: threading.Event, key: str = "**", duration: float = 0.0) -> int:
    """Print every sample under `cell/<id>/<key>` and liveliness changes until stopped."""
    console = Console()
    deadline = time.monotonic() + duration if duration > 0 else float("inf")
    with open_session(cfg.bus, listen=False) as session:
        sub = session.declare_subscriber(keys.key(cfg.cell.id, key))
        live = session.liveliness().declare_subscriber(
            keys.key(cfg.cell.id, f"{keys.ALIVE}/**"), history=True
        )
        while not stop.is_set() and time.monotonic() < deadline:
            got = False
            while (sample := sub.try_recv()) is not None:
                console.print(describe(sample), markup=False, highlight=False)
                got = True
            while (token := live.try_recv()) is not None:
                state = "up" if token.kind == zenoh.SampleKind.PUT else "down"
                console.print(f"[bold]{token.key_expr}[/bold] {state}")
                got = True
            if not got:
                time.sleep(0.01)
    return 0
