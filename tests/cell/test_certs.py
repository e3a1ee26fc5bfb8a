"""The cell's CA and role certificates (`cell certs`), and a peer's checks of its own."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import zenoh

from cell.bus.certs import ROLES, CertError, check_role, make_certs, show_certs
from cell.bus.security import access_control, secured
from cell.bus.session import BusOpenError, open_session, zenoh_config
from cell.cli import main
from cell.config import BusSection
from tests.e2e.conftest import free_port


def test_a_certificate_per_role_signed_by_the_ca(tmp_path: Path) -> None:
    make_certs(tmp_path)
    infos = show_certs(tmp_path)
    assert [i.file for i in infos] == ["ca.pem", *sorted(f"{r}.pem" for r in ROLES)]
    assert all(i.signed_by_ca and not i.expired for i in infos)
    assert {i.role for i in infos[1:]} == set(ROLES)
    assert (tmp_path / "control.key").stat().st_mode & 0o077 == 0  # keys are the owner's
    for role in ROLES:
        check_role(tmp_path, role)


def test_a_role_added_later_joins_the_same_ca(tmp_path: Path) -> None:
    make_certs(tmp_path, roles=("sim",))
    ca = (tmp_path / "ca.pem").read_bytes()
    make_certs(tmp_path, roles=("control",))
    assert (tmp_path / "ca.pem").read_bytes() == ca
    check_role(tmp_path, "sim")
    check_role(tmp_path, "control")


def test_an_expired_missing_or_foreign_certificate_is_refused_by_name(tmp_path: Path) -> None:
    make_certs(tmp_path / "a", roles=("sim",), days=0)
    with pytest.raises(CertError, match=r"sim\.pem: expired"):
        check_role(tmp_path / "a", "sim")
    with pytest.raises(CertError, match=r"control\.pem is missing"):
        check_role(tmp_path / "a", "control")
    make_certs(tmp_path / "b", roles=("control",))
    (tmp_path / "b" / "ca.pem").write_bytes((tmp_path / "a" / "ca.pem").read_bytes())
    with pytest.raises(CertError, match=r"control\.pem: not signed by"):
        check_role(tmp_path / "b", "control")
    bus = BusSection(listen=[], connect=["tcp/127.0.0.1:7"], tls_dir=str(tmp_path / "a"))
    with pytest.raises(BusOpenError, match="expired"):
        open_session(bus, role="sim")  # refused before anything is opened


def test_tls_turns_every_endpoint_to_tls_with_the_roles_certificate(tmp_path: Path) -> None:
    make_certs(tmp_path)
    bus = BusSection(tls_dir=str(tmp_path))
    conf = zenoh_config(bus, listen=True, role="perception")
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
    assert tls["connect_certificate"].endswith("perception.pem")
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert secured(["tcp/10.0.0.1:7447", "tls/a:1", "udp/b:2"]) == [
        "tls/10.0.0.1:7447", "tls/a:1", "udp/b:2"]
    plain = zenoh_config(BusSection(), listen=True)
    assert json.loads(plain.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(plain.get_json("access_control"))["enabled"] is False


def test_only_control_may_release_the_estop_or_move() -> None:
    acl = access_control()
    rules = {r["id"]: r for r in acl["rules"]}
    granted = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    release = [r for r, rule in rules.items()
               if any(k.endswith("robot/estop/release") for k in rule["key_exprs"])]
    assert [who for who, g in granted.items() if g & set(release)] == ["control"]
    moves = [r for r, rule in rules.items() if "query" in rule["messages"]
             and "ingress" in rule["flows"]
             and any(k.endswith("robot/move") for k in rule["key_exprs"])]
    assert [who for who, g in granted.items() if g & set(moves)] == ["control"]


def test_cell_certs_makes_and_shows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["certs", str(tmp_path / "c")]) == 0
    assert main(["certs", "--show", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "control.pem" in out and "valid" in out
    assert main(["certs", "--show", str(tmp_path / "none")]) == 2
    assert "no CA certificate" in capsys.readouterr().err


@pytest.mark.parametrize("wrong", ["another CA", "expired", "none"])
def test_a_listening_peer_with_a_bad_certificate_is_refused_by_name_and_reason(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, wrong: str
) -> None:
    cell = tmp_path / "cell"
    make_certs(cell)
    theirs = tmp_path / "theirs"  # the certificates the peer listening there shows
    if wrong == "another CA":
        make_certs(theirs, roles=("sim",))
    elif wrong == "expired":  # the cell's own CA, but out of date
        theirs.mkdir()
        for name in ("ca.pem", "ca.key"):
            (theirs / name).write_bytes((cell / name).read_bytes())
        make_certs(theirs, roles=("sim",), days=0)
    else:
        theirs = cell
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # started as a stranger would, past the start-up check of its own certificate
    listener = zenoh.open(zenoh_config(BusSection(listen=[endpoint], tls_dir=str(theirs)),
                                       listen=True, role="sim"))
    try:
        bus = BusSection(listen=[], connect=[endpoint], tls_dir=str(cell))
        if wrong == "none":
            open_session(bus, role="control").close()
            return
        with caplog.at_level(logging.ERROR, logger="cell.bus.session"), \
                pytest.raises(BusOpenError) as refused:
            open_session(bus, role="control")
        reason = "not signed by" if wrong == "another CA" else "expired on"
        line = f"refused the peer at tls/{endpoint[4:]} (sim): its certificate"
        assert line in str(refused.value) and reason in str(refused.value)
        assert any(line in r.getMessage() and reason in r.getMessage() for r in caplog.records)
    finally:
        listener.close()
