"""`cell run --truth FILE` goes through the bench: the sim's truth saved at the end of a run."""

from __future__ import annotations

import json
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from cell.bench.truth import save_truth
from cell.bus import keys
from cell.bus.client import wait_alive
from cell.bus.codec import JSON, encode
from cell.bus.session import open_session
from cell.config import BusSection
from sim.truth import SIM_TRUTH

CELL = "truthtest"
TRUTH = {"stamp": 1.0, "pellets": [{"id": 3, "state": "sleeping", "location": "bin"}]}


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A sim-like peer (listening) and a launcher-like peer (connecting) on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    sim = open_session(BusSection(listen=[endpoint]), listen=True)
    launcher = open_session(BusSection(listen=[], connect=[endpoint]))
    yield sim, launcher
    launcher.close()
    sim.close()


def test_save_truth_writes_the_reply(sessions: tuple[zenoh.Session, zenoh.Session],
                                     tmp_path: Path) -> None:
    sim, launcher = sessions
    queryable = sim.declare_queryable(
        keys.key(CELL, SIM_TRUTH), lambda q: q.reply(q.key_expr, encode(TRUTH), encoding=JSON)
    )
    token = sim.liveliness().declare_token(keys.alive(CELL, "driver"))
    assert wait_alive(launcher, keys.alive(CELL, "driver"), 10.0)
    out = tmp_path / "truth.json"
    save_truth(launcher, CELL, out)
    assert json.loads(out.read_text()) == TRUTH
    token.undeclare()
    queryable.undeclare()


def test_save_truth_without_a_sim_writes_nothing(
        sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    _, launcher = sessions
    out = tmp_path / "truth.json"
    save_truth(launcher, CELL, out)
    assert not out.exists()
    assert "no sim/truth" in caplog.text
