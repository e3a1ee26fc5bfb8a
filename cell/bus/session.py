"""Open Zenoh sessions from the `bus` config section, and follow who is alive on them."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import zenoh

from cell.bus.certs import CertError, check_peer, check_role
from cell.bus.security import access_control, secured, tls_link
from cell.config import BusSection

logger = logging.getLogger(__name__)


def _base_config(bus: BusSection, mode: str) -> zenoh.Config:
    """The pass-through JSON5 file (or an empty config) with the mode and scouting set."""
    if bus.security.config_file:
        conf = zenoh.Config.from_file(str(Path(bus.security.config_file)))
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    return conf


def zenoh_config(bus: BusSection, *, listen: bool, role: str = "monitor") -> zenoh.Config:
    """Zenoh config of a peer: the first one listens on `bus.listen`, the others connect.

    With `bus.tls_dir`, every endpoint is TLS, the peer shows its `role`'s certificate
    and applies the cell's access rules (`cell.bus.security`).
    """
    conf = _base_config(bus, bus.mode)
    ends: dict[str, list[str]] = {"listen": bus.listen, "connect": bus.connect,
                                  "peer_listen": bus.peer_listen}
    if bus.tls_dir:
        ends = {name: secured(e) for name, e in ends.items()}
        conf.insert_json5("transport/link/tls",
                          json.dumps(tls_link(Path(bus.tls_dir).expanduser(), role)))
        conf.insert_json5("access_control", json.dumps(access_control()))
    if listen and bus.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(ends["listen"]))
        if ends["connect"]:
            conf.insert_json5("connect/endpoints", json.dumps(ends["connect"]))
    else:
        # peers do not route for each other: each listens too, and gossip meshes them
        peer_listen = ends["peer_listen"] if bus.mode == "peer" else []
        conf.insert_json5("listen/endpoints", json.dumps(peer_listen))
        conf.insert_json5("connect/endpoints", json.dumps(ends["connect"] or ends["listen"]))
    return conf


def router_config(bus: BusSection, *, admin: bool = False) -> zenoh.Config:
    """Zenoh config of `cell router`: Zenoh's own router on `bus.listen`, joined to `bus.connect`.

    `admin` serves Zenoh's admin space (`@/<zid>/router/**`) read-only, so stock Zenoh
    tools can see who is connected and what is routed.
    """
    conf = _base_config(bus, "router")
    conf.insert_json5("listen/endpoints", json.dumps(bus.listen))
    conf.insert_json5("connect/endpoints", json.dumps(bus.connect))
    if admin:
        conf.insert_json5("adminspace", json.dumps({"enabled": True,
                                                    "permissions": {"read": True,
                                                                    "write": False}}))
    return conf


class BusOpenError(RuntimeError):
    """The session could not be opened (an endpoint in use, not bindable): says which."""


def open_session(bus: BusSection, *, listen: bool = False, role: str = "monitor") -> zenoh.Session:
    """Open a session; the first peer (listen=True) binds the listen endpoints.

    `role` (sim, perception, control, monitor, dashboard) picks the certificate when
    `bus.tls_dir` is set. A session that cannot be opened (a listen port in use, an
    address not on this host, a certificate missing, expired or not of the cell's CA)
    raises BusOpenError with the reason in one line.
    """
    if bus.tls_dir:
        folder = Path(bus.tls_dir).expanduser()
        try:
            check_role(folder, role)
        except CertError as exc:
            raise BusOpenError(str(exc)) from exc
        connect = bus.connect if listen and bus.mode == "peer" else bus.connect or bus.listen
        for endpoint in secured(connect):
            refused = check_peer(endpoint, folder, role)
            if refused is not None:
                logger.error("%s", refused)
                raise BusOpenError(refused)
    return open_config(zenoh_config(bus, listen=listen, role=role))


def open_config(conf: zenoh.Config) -> zenoh.Session:
    """Open a session of a Zenoh config; BusOpenError with the reason in one line."""
    logger.debug("opening zenoh session")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        # Zenoh appends its source location and brackets the OS's reason
        reason = str(exc).split(" at /", 1)[0].replace("[", "").rstrip(".]")
        raise BusOpenError(f"cannot open the bus: {reason}") from exc


def track_alive(alive: set[str], sample: zenoh.Sample, prefix: str) -> tuple[str, bool]:
    """Add or drop the component a liveliness sample under `prefix` names: (name, present)."""
    name = str(sample.key_expr)[len(prefix) :]
    present = sample.kind == zenoh.SampleKind.PUT
    if present:
        alive.add(name)
    else:
        alive.discard(name)
    return name, present
