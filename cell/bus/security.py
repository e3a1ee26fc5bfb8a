"""Mutual TLS and access control by role: who may do what on the cell's bus.

With `bus.tls_dir` set, every link is TLS with both ends showing a certificate of the
cell's CA (`cell certs DIR`), and every peer filters what it sends and receives by the
common name of the peer at the other end (Zenoh's access control), the same rules on
every peer:

- `sim` publishes `robot/state` and `camera/image`, serves `robot/move`,
  `robot/gripper`, `camera/capture` and `sim/*`, and holds `alive/driver`;
- `perception` serves `perception/*`, publishes `perception/overlay`, and holds
  `alive/perception/*`;
- `control` (`cell control`, `cell run`'s launcher, `cell calibrate`) queries the robot,
  the camera, perception and the sim, engages and releases
  the e-stop (`robot/estop/release`), publishes `tree/snapshot`, `events` and
  `metrics`, and holds `alive/controller`;
- `camera` (`cell camera`, a real camera) serves `camera/capture`, publishes
  `camera/image`, and holds `alive/camera`;
- `monitor` and `dashboard` engage (not release) the e-stop.

Everyone with a certificate may subscribe to anything under `cell/` and watch who is
alive. Everything else is denied: a monitor's queryable on `robot/move` is never
declared to the others (no move reaches it), its `robot/state` never arrives, and a
peer without a certificate of this CA cannot open a link at all.

What it does not do: keep a role's own key safe (a stolen `control.key` is the control
role), or protect a peer from code running as itself. Without `bus.tls_dir` the bus is
open to anyone who can reach its endpoints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cell.bus import keys
from cell.bus.certs import role_files

WATCHERS = ("monitor", "dashboard")


def _k(*suffixes: str) -> list[str]:
    return [f"cell/*/{s}" for s in suffixes]


SIM_SERVES = _k(keys.ROBOT_MOVE, keys.ROBOT_GRIPPER, keys.CAMERA_CAPTURE, "sim/**")
PERCEPTION_SERVES = _k("perception/**")
CAMERA_SERVES = _k(keys.CAMERA_CAPTURE)
PUBLISHES: dict[str, list[str]] = {
    "sim": _k(keys.ROBOT_STATE, keys.CAMERA_IMAGE),
    "perception": _k(keys.PERCEPTION_OVERLAY),
    "camera": _k(keys.CAMERA_IMAGE),
    "control": _k(keys.TREE_SNAPSHOT, keys.EVENTS, keys.METRICS, keys.ROBOT_ESTOP,
                  keys.ROBOT_ESTOP_RELEASE),
    "monitor": _k(keys.ROBOT_ESTOP),
    "dashboard": _k(keys.ROBOT_ESTOP),
}
TOKENS = {"sim": _k("alive/driver"), "perception": _k("alive/perception/**"),
          "control": _k("alive/controller"), "camera": _k("alive/camera")}


def _rule(rule_id: str, messages: list[str], flows: list[str],
          key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "messages": messages, "flows": flows,
            "key_exprs": key_exprs}


def access_control() -> dict[str, Any]:
    """The Zenoh `access_control` section every peer applies (subjects: the roles' names).

    Seen from any peer, of the peer R at the other end: R publishes (its `put` comes in),
    subscribes (its declaration comes in, `put`s go out to it), queries (its `query`
    comes in, `reply` goes out), serves (its queryable's declaration and `reply` come in,
    `query` goes out to it), and holds liveliness tokens.
    """
    rules = [
        _rule("watch", ["declare_subscriber", "declare_liveliness_subscriber",
                        "liveliness_query"], ["ingress"], ["cell/**"]),
        _rule("be watched", ["put", "liveliness_token"], ["egress"], ["cell/**"]),
        # a peer tells every other what it serves and wants; each other's ingress decides
        _rule("be told", ["declare_subscriber", "declare_queryable",
                          "declare_liveliness_subscriber", "liveliness_query"], ["egress"],
              ["cell/**"]),
        _rule("sim serves", ["declare_queryable", "reply"], ["ingress"], SIM_SERVES),
        _rule("sim is asked", ["query"], ["egress"], SIM_SERVES),
        _rule("perception serves", ["declare_queryable", "reply"], ["ingress"],
              PERCEPTION_SERVES),
        _rule("perception is asked", ["query"], ["egress"], PERCEPTION_SERVES),
        _rule("camera serves", ["declare_queryable", "reply"], ["ingress"], CAMERA_SERVES),
        _rule("camera is asked", ["query"], ["egress"], CAMERA_SERVES),
        _rule("control asks", ["query"], ["ingress"], SIM_SERVES + PERCEPTION_SERVES),
        _rule("control is answered", ["reply"], ["egress"], SIM_SERVES + PERCEPTION_SERVES),
    ]
    rules += [_rule(f"{r} publishes", ["put"], ["ingress"], k) for r, k in PUBLISHES.items()]
    rules += [_rule(f"{r} is alive", ["liveliness_token"], ["ingress"], k)
              for r, k in TOKENS.items()]
    everyone = ["watch", "be watched", "be told"]
    grants = {
        "sim": everyone + ["sim serves", "sim is asked", "sim publishes", "sim is alive"],
        "perception": everyone + ["perception serves", "perception is asked",
                                  "perception publishes", "perception is alive"],
        "camera": everyone + ["camera serves", "camera is asked", "camera publishes",
                              "camera is alive"],
        "control": everyone + ["control asks", "control is answered", "control publishes",
                               "control is alive"],
        **{w: everyone + [f"{w} publishes"] for w in WATCHERS},
    }
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "cert_common_names": [role]} for role in grants],
        "policies": [{"id": role, "rules": granted, "subjects": [role]}
                     for role, granted in grants.items()],
    }


def tls_link(folder: Path, role: str) -> dict[str, Any]:
    """The Zenoh `transport/link/tls` section of a peer of `role`: mutual TLS, this CA only."""
    ca, cert, key = role_files(folder, role)
    return {
        "root_ca_certificate": str(ca),
        "listen_certificate": str(cert), "listen_private_key": str(key),
        "connect_certificate": str(cert), "connect_private_key": str(key),
        "enable_mtls": True,
        # the peer connected to must show a certificate naming its address (`cell certs
        # --host`; 127.0.0.1 and localhost by default)
        "verify_name_on_connect": True,
    }


def secured(endpoints: list[str]) -> list[str]:
    """The endpoints with TLS where they say TCP (`tcp/127.0.0.1:7447` -> `tls/...`)."""
    return [f"tls/{e[4:]}" if e.startswith("tcp/") else e for e in endpoints]
