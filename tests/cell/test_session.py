"""`track_alive` follows liveliness tokens on a real loopback bus (the monitor's peer list)."""

from __future__ import annotations

import socket
import threading

import zenoh

from cell.bus import keys
from cell.bus.session import open_session, track_alive
from cell.config import BusSection

CELL = "alivetest"


def test_track_alive_adds_and_drops_a_peer() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    prefix = keys.key(CELL, f"{keys.ALIVE}/")
    alive: set[str] = set()
    changes: list[tuple[str, bool]] = []
    changed = threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with changed:
            changes.append(track_alive(alive, sample, prefix))
            changed.notify_all()

    with open_session(BusSection(listen=[endpoint]), listen=True) as watcher, \
            open_session(BusSection(listen=[], connect=[endpoint])) as peer:
        sub = watcher.liveliness().declare_subscriber(prefix + "**", on_alive, history=True)
        token = peer.liveliness().declare_token(keys.alive(CELL, "perception/0"))
        with changed:
            assert changed.wait_for(lambda: len(changes) >= 1, timeout=10.0)
            assert changes[0] == ("perception/0", True) and alive == {"perception/0"}
        token.undeclare()
        with changed:
            assert changed.wait_for(lambda: len(changes) >= 2, timeout=10.0)
            assert changes[1] == ("perception/0", False) and alive == set()
        sub.undeclare()
