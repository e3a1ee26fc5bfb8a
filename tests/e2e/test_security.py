"""Mutual TLS and access control by role (`bus.tls_dir`), against a real `cell sim`.

Who may do what is the table of `cell.bus.security`; these are the cases an attacker
on the same machine tries. What must not happen is checked over a window in which what
must happen is seen (a state arrives, a reply comes), never on a bare sleep.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cell.bus import keys
from cell.bus.certs import make_certs
from cell.bus.codec import decode_object, encode
from cell.bus.session import BusOpenError, open_session, zenoh_config
from cell.config import BusSection
from tests.e2e.conftest import Cell, States, start_cell, stop_cell

pytestmark = pytest.mark.e2e

WINDOW_S = 3.0  # how long a denied thing is given to happen anyway


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("certs")
    make_certs(folder)
    return folder


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory, certs: Path) -> Iterator[Cell]:
    """`cell sim` on mutual TLS; its `session` is the control role's."""
    c = start_cell(tmp_path_factory.mktemp("tls"), "sim", "sim.pellets=2", "sim.seed=1",
                   'sim.idle_clock="wall"', tls_dir=certs)
    yield c
    stop_cell(c)


def peer(cell: Cell, certs: Path | None, role: str, checked: bool = True) -> zenoh.Session:
    """Another process's session on the cell's TLS endpoint, as `role` (no certificate: None).

    `checked=False` opens it as a stranger's own Zenoh would, without the checks a cell
    peer makes first (which refuse a cell of another CA before anything is sent).
    """
    bus = BusSection(listen=[], connect=[cell.endpoint], tls_dir=str(certs) if certs else None)
    if checked:
        return open_session(bus, role=role)
    return zenoh.open(zenoh_config(bus, listen=False, role=role))


def move(session: zenoh.Session, cell: Cell, joints: list[float]) -> list[dict[str, Any]]:
    """robot/move replies (payloads) to a joint move from this session."""
    replies = session.get(cell.key(keys.ROBOT_MOVE), payload=encode({"joints": joints}),
                          timeout=20.0)
    return [decode_object(r.ok.payload.to_bytes()) or {} for r in replies if r.ok is not None]


def alive(session: zenoh.Session, cell: Cell) -> list[str]:
    return [str(r.ok.key_expr) for r in
            session.liveliness().get(cell.key("alive/**"), timeout=WINDOW_S) if r.ok]


@pytest.mark.parametrize("who", ["no certificate", "another CA"])
def test_a_peer_without_a_certificate_of_the_cell_sees_nothing(
    cell: Cell, certs: Path, tmp_path: Path, who: str
) -> None:
    other = None
    if who == "another CA":
        other = tmp_path / "other"
        make_certs(other)
        # a peer of the other CA's cell is told at once whom it met and why not
        with pytest.raises(BusOpenError, match=r"refused the peer at tls/.* \(sim\): its "
                           r"certificate is not signed by"):
            peer(cell, other, "control")
    stranger = peer(cell, other, "control", checked=False)
    watching = States(cell.session, cell.key(keys.ROBOT_STATE))
    try:
        seen = States(stranger, cell.key(keys.ROBOT_STATE))
        assert alive(stranger, cell) == []
        # in the same window the cell's own control sees the sim's states go by
        assert watching.next(timeout=WINDOW_S) is not None
        assert seen.samples == []
        assert move(stranger, cell, [0.0] * 7) == []
    finally:
        stranger.close()


def test_a_monitor_watches_but_cannot_move_release_or_fake_a_state(
    cell: Cell, certs: Path
) -> None:
    monitor = peer(cell, certs, "monitor")
    control = States(cell.session, cell.key(keys.ROBOT_STATE))
    try:
        assert cell.key("alive/driver") in alive(monitor, cell)
        watched = States(monitor, cell.key(keys.ROBOT_STATE))
        before = watched.next()
        assert before is not None and before["mode"] == "idle"  # it sees the arm
        target = [q + 0.05 for q in before["q"]]
        assert move(monitor, cell, target) == []  # its move reaches no one
        # a fake state it publishes never reaches the controller
        monitor.put(cell.key(keys.ROBOT_STATE), encode({**before, "mode": "estop", "stamp": -1}))
        # it may stop the arm...
        monitor.put(cell.key(keys.ROBOT_ESTOP), encode({"engaged": True, "reason": "monitor"}))
        assert control.until(lambda s: s["mode"] == "estop") is not None
        # ... but not release it, neither way
        monitor.put(cell.key(keys.ROBOT_ESTOP), encode({"engaged": False}))
        monitor.put(cell.key(keys.ROBOT_ESTOP_RELEASE), encode({"engaged": False}))
        n = len(control.samples)
        for k in range(3):  # the next states (1 Hz idle, and on every change) stay halted
            state = control.next(after=n + k)
            assert state is not None and state["mode"] == "estop", state
        assert all(s.get("stamp") != -1 for s in control.samples)
        # the control role releases it
        cell.session.put(cell.key(keys.ROBOT_ESTOP_RELEASE), encode({"engaged": False}))
        assert control.until(lambda s: s["mode"] == "idle") is not None
        assert control.samples[-1]["q"] == pytest.approx(before["q"], abs=1e-3)  # not moved
    finally:
        monitor.close()


def test_control_moves_the_arm_and_a_strangers_queryable_gets_none(
    cell: Cell, certs: Path
) -> None:
    """A `complete=True` queryable on robot/move declared with the monitor certificate
    would take every move on an open bus; here it is never declared to the controller."""
    rogue = peer(cell, certs, "monitor")
    taken: list[str] = []

    def steal(query: zenoh.Query) -> None:
        taken.append(str(query.key_expr))
        query.reply(query.key_expr, encode({"ok": True, "duration": 0.0}))

    queryable = rogue.declare_queryable(cell.key(keys.ROBOT_MOVE), steal, complete=True)
    states = States(cell.session, cell.key(keys.ROBOT_STATE))
    try:
        start = states.next()
        assert start is not None
        for k in range(3):
            target = [q + 0.03 * (1 if k % 2 == 0 else -1) for q in start["q"]]
            replies = move(cell.session, cell, target)
            assert len(replies) == 1 and replies[0].get("ok") is True, replies
            assert replies[0]["duration"] > 0  # the arm's motion, not the rogue's answer
            assert replies[0]["state"]["q"] == pytest.approx(target, abs=2e-3)
        # asked of every queryable, only the sim answers: the rogue's was never declared
        here = states.next()
        assert here is not None
        everyone = cell.session.get(cell.key(keys.ROBOT_MOVE), timeout=20.0,
                                    payload=encode({"joints": here["q"]}),
                                    target=zenoh.QueryTarget.ALL)
        assert len([r for r in everyone if r.ok is not None]) == 1
        assert taken == []
    finally:
        queryable.undeclare()
        rogue.close()
