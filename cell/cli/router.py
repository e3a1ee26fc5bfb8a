"""`cell router`: Zenoh's own router, for a site whose cells and workers sit on several hosts.

Peers on one host find each other through the launcher's endpoint; across hosts they
need a meeting point that every host can reach and that forwards between them. That is
a Zenoh router, not a relay of ours: it routes by key expression, keeps liveliness and
queryables across the site, and stock Zenoh tools can inspect it (`--admin`). The
processes of a cell join it with `--connect tcp/ROUTER:7447 --mode client`.
"""

from __future__ import annotations

import logging
import threading

from cell.bus.session import BusOpenError, open_config, router_config
from cell.config import CellConfig

logger = logging.getLogger(__name__)


def main(cfg: CellConfig, stop: threading.Event, admin: bool = False) -> int:
    """Route until stopped; exit status 2 if the endpoints cannot be bound."""
    if cfg.bus.tls_dir:
        raise BusOpenError("cell router does not take bus.tls_dir yet: with a router, run "
                           "the cell on the plain bus inside a trusted network")
    with open_config(router_config(cfg.bus, admin=admin)) as session:
        logger.info("zenoh router %s listening on %s%s", session.zid(),
                    ", ".join(cfg.bus.listen), " (admin space on)" if admin else "")
        stop.wait()
    return 0
