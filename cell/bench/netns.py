"""Hosts on one machine: Linux network namespaces on one bridge, with 10.77.0.x addresses.

Each host is a namespace with its loopback and one veth `eth0`; the other end of every
veth sits on a bridge in a namespace of its own (the switch), so no address is added to
the machine's own namespace and all traffic stays between namespaces made here.
Processes run in a host with `ip netns exec`; a link goes down with `ip link set`. Needs
root and iproute2 (`make test` installs it). A `local` site runs the same processes on
this host's loopback instead, for a comparison.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cell.bench.runner import stop_processes

SUBNET = "10.77.0"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


@dataclass
class Site:
    """Hosts by name, each with its address; the processes started in them."""

    prefix: str
    hosts: dict[str, str] = field(default_factory=dict)  # name -> address
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    local: bool = False  # every host is this one, on loopback

    def ns(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def start(self, host: str, argv: Sequence[str], log: Path,
              stdin: int | None = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
        """Run `argv` in `host`, its output to `log`."""
        path = os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH")) if p)
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=path)
        prefix = [] if self.local else ["ip", "netns", "exec", self.ns(host)]
        proc = subprocess.Popen([*prefix, *argv], stdout=log.open("wb"),
                                stderr=subprocess.STDOUT, env=env, stdin=stdin)
        self.procs.append(proc)
        return proc

    def cell(self, host: str, log: Path, *args: str) -> subprocess.Popen[bytes]:
        """`cell ARGS` in `host`."""
        return self.start(host, [sys.executable, "-m", "cell.cli", *args], log)

    def link(self, host: str, up: bool) -> None:
        """Take the host's only link down or up."""
        _ip("-n", self.ns(host), "link", "set", "eth0", "up" if up else "down")

    def close(self) -> None:
        """Stop every process (SIGTERM, then kill) and delete the namespaces."""
        stop_processes(self.procs)
        if self.local:
            return
        for name in [*self.hosts, "switch"]:
            subprocess.run(["ip", "netns", "del", self.ns(name)], capture_output=True,
                           timeout=30)


def local_site(hosts: Sequence[str]) -> Site:
    """The same hosts, all of them this one (127.0.0.1)."""
    return Site("local", dict.fromkeys(hosts, "127.0.0.1"), local=True)


def make_site(hosts: Sequence[str]) -> Site:
    """Namespaces `hosts` on one bridge: host i gets 10.77.0.(i+1)."""
    site = Site(f"mp{os.getpid()}")
    try:
        sw = site.ns("switch")
        _ip("netns", "add", sw)
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for i, host in enumerate(hosts):
            ns, port = site.ns(host), f"p{i}"
            _ip("netns", "add", ns)
            site.hosts[host] = f"{SUBNET}.{i + 1}"
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port,
                "netns", sw)
            _ip("-n", sw, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{site.hosts[host]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except BaseException:
        site.close()
        raise
    return site


def wait_for_line(path: Path, text: str, timeout: float,
                  proc: subprocess.Popen[bytes] | None = None) -> bool:
    """Whether `text` shows in the file at `path` within `timeout` (False if `proc` ends)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False
