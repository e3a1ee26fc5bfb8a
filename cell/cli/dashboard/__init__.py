"""`cell dashboard`: a live web page of the cell, served from Zenoh subscriptions.

One peer (the `dashboard` role) subscribes to `cell/*/**` and to the liveliness tokens
under `cell/*/alive/**`, keeps the newest of each key per cell (`hub`), and serves a page
that shows one cell at a time (`server`): the camera frame or the perception overlay,
the behaviour tree folded to its running branch, the counts and a progress bar, each
placed pellet's cycle by stage, the events and who is alive. It is read-only but for the
e-stop: anyone watching the cell must be able to stop it at once, and only someone who
confirms may let it move again (and, with TLS, only the control role can).

The page is three plain files (`static/`), no build step, nothing fetched from the
internet: the cell may have no way out to it.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import socket
import threading

from cell.bus import keys
from cell.bus.session import open_session
from cell.cli.dashboard.hub import Hub
from cell.cli.dashboard.server import Dashboard, Settings, bind, serve
from cell.config import CellConfig

logger = logging.getLogger(__name__)


class DashboardError(RuntimeError):
    """The dashboard cannot start (its port is taken): says which, in one line."""


def main(cfg: CellConfig, stop: threading.Event, host: str = "127.0.0.1", port: int = 8080,
         cell_id: str | None = None, frame_hz: float = 2.0) -> int:
    """Serve the page on host:port until `stop` is set; watch every cell, or only `cell_id`."""
    try:
        sock = bind(host, port)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise DashboardError(f"dashboard port {port} is in use on {host}") from exc
        raise DashboardError(f"dashboard cannot listen on {host}:{port}: "
                             f"{exc.strerror or exc}") from exc
    watched = f"cell/{cell_id or '*'}/"
    endpoints = ", ".join(cfg.bus.connect or cfg.bus.listen)
    settings = Settings(preferred=cell_id or cfg.cell.id, where=f"{watched}** on {endpoints}",
                        tls=bool(cfg.bus.tls_dir), frame_hz=frame_hz)
    hub = Hub(prefix="cell/")
    try:
        with open_session(cfg.bus, role="dashboard") as session:
            session.declare_subscriber(f"{watched}**", hub.on_sample)
            session.liveliness().declare_subscriber(f"{watched}{keys.ALIVE}/**", hub.on_token,
                                                    history=True)
            logger.info("watching %s", settings.where)
            asyncio.run(_run(Dashboard(hub, session, settings), sock, stop))
    finally:
        sock.close()
    return 0


async def _run(dashboard: Dashboard, sock: socket.socket, stop: threading.Event) -> None:
    loop = asyncio.get_running_loop()
    stopped: asyncio.Future[None] = loop.create_future()

    def done() -> None:
        if not stopped.done():
            stopped.set_result(None)

    def wait_stop() -> None:
        stop.wait()
        loop.call_soon_threadsafe(done)

    threading.Thread(target=wait_stop, name="dashboard-stop", daemon=True).start()
    await serve(dashboard, sock, stopped)
