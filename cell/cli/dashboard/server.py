"""The dashboard's web side: the page, one server-sent event stream per page, frames, e-stop.

A page opens `/api/stream` (an `EventSource`) and gets, at most `PUSH_HZ` times a second
and only when something changed, what changed of its cell since the last message (counts,
tree, robot mode, new events, new cycles, who is alive) and, at most `frame_hz` times a
second, that a newer frame is there; it then fetches the frame as a JPEG. Server-sent
events rather than websockets: everything flows one way but the e-stop, which is a plain
POST. A POST must be JSON (a cross-site form cannot send that without asking first), and
a release must say `confirm: true` — the page asks the user before it sends it.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from aiohttp import web

from cell.bus import keys
from cell.cli.dashboard.hub import Cursor, Hub

logger = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
PUSH_HZ = 2.0  # page updates per second at most (a redraw of the page costs the browser)
HEARTBEAT_S = 10.0  # a comment line keeps proxies and the page's timeout quiet
SHUTDOWN_S = 2.0


@dataclass(frozen=True)
class Settings:
    """What the page is told about where it watches, and the frame rate it gets."""

    preferred: str  # cell.id of the config: shown first when alive
    where: str  # the key expression and endpoints watched, for the "no cell" message
    tls: bool  # with TLS only the control role releases the e-stop
    frame_hz: float


class Waker:
    """Wakes the pages' stream tasks (on the event loop) from Zenoh's threads, coalesced."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.event = asyncio.Event()
        self._pending = False

    def __call__(self) -> None:
        """Any thread: something changed."""
        if not self._pending:
            self._pending = True
            self.loop.call_soon_threadsafe(self.set)

    def set(self) -> None:
        """On the loop: wake every waiter once."""
        self._pending = False
        event, self.event = self.event, asyncio.Event()
        event.set()


async def _wait(event: asyncio.Event, timeout: float) -> bool:
    try:
        await asyncio.wait_for(event.wait(), timeout)
    except TimeoutError:
        return False
    return True


def _error(status: int, code: str, message: str) -> web.Response:
    return web.json_response({"ok": False, "error": {"code": code, "message": message}},
                             status=status)


class Dashboard:
    """The aiohttp application over a hub and the one session the e-stop is put on."""

    def __init__(self, hub: Hub, session: zenoh.Session, settings: Settings) -> None:
        self.hub = hub
        self.session = session
        self.settings = settings
        self.closing = False
        self.waker: Waker | None = None

    def app(self) -> web.Application:
        """The routes: the page, its stream, frames and the two e-stop actions."""
        app = web.Application()
        app.router.add_get("/", self.index)
        app.router.add_static("/static", STATIC)
        app.router.add_get("/api/stream", self.stream)
        app.router.add_get("/api/cell/{cell}/image/{kind}", self.image)
        app.router.add_post("/api/cell/{cell}/estop", self.engage)
        app.router.add_post("/api/cell/{cell}/release", self.release)
        app.on_startup.append(self._started)
        app.on_shutdown.append(self._shutdown)
        return app

    async def _started(self, _app: web.Application) -> None:
        self.waker = Waker(asyncio.get_running_loop())
        self.hub.listeners.append(self.waker)

    async def _shutdown(self, _app: web.Application) -> None:
        self.closing = True
        if self.waker is not None:
            self.hub.listeners.remove(self.waker)
            self.waker.set()

    async def index(self, _request: web.Request) -> web.FileResponse:
        """The page."""
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def stream(self, request: web.Request) -> web.StreamResponse:
        """Server-sent events: a hello, then what changed of the page's cell, throttled."""
        assert self.waker is not None
        chosen = request.query.get("cell") or None
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                           "Cache-Control": "no-cache"})
        await resp.prepare(request)
        s = self.settings
        hello = {"hello": {"preferred": s.preferred, "where": s.where, "tls": s.tls,
                           "frame_hz": s.frame_hz}}
        await resp.write(f"data: {json.dumps(hello)}\n\n".encode())
        loop = asyncio.get_running_loop()
        cell: str | None = chosen
        cursor = Cursor()
        cells: list[dict[str, Any]] | None = None
        last_frame = last_write = -1e9
        try:
            while not self.closing:
                changed = self.waker.event  # taken first: a change while building wakes us
                msg: dict[str, Any] = {}
                now = loop.time()
                summary = self.hub.summary()
                if summary != cells:
                    cells = msg["cells"] = summary
                if chosen is None:
                    auto = self.hub.default_cell(s.preferred, cell)
                    if auto != cell:
                        cell, cursor = auto, Cursor()
                        msg["reset"] = True
                watch = self.hub.cells.get(cell) if cell is not None else None
                wait_s = HEARTBEAT_S
                if watch is not None:
                    next_frame = last_frame + 1.0 / s.frame_hz
                    delta = watch.since(cursor, images=now >= next_frame)
                    if "images" in delta:
                        last_frame = now
                    elif watch.images_pending(cursor):  # held back: wake when it is due
                        wait_s = max(next_frame - now, 0.0)
                    msg.update(delta)
                if msg:
                    msg["cell"] = cell
                    await resp.write(f"data: {json.dumps(msg)}\n\n".encode())
                    last_write = now
                await asyncio.sleep(1.0 / PUSH_HZ)
                if (not await _wait(changed, wait_s)
                        and loop.time() - last_write >= HEARTBEAT_S):
                    await resp.write(b": ping\n\n")
                    last_write = loop.time()
        except (ConnectionResetError, ConnectionError):
            logger.debug("a page went away")
        return resp

    async def image(self, request: web.Request) -> web.Response:
        """The cell's newest `camera` frame or perception `overlay`, as a JPEG."""
        watch = self.hub.cells.get(request.match_info["cell"])
        image = watch.image(request.match_info["kind"]) if watch is not None else None
        if image is None:
            return _error(404, "no_image", "no such frame yet")
        try:
            jpeg = await asyncio.get_running_loop().run_in_executor(None, image.jpeg)
        except (ValueError, KeyError) as exc:
            return _error(422, "bad_frame", str(exc))
        return web.Response(body=jpeg, content_type="image/jpeg",
                            headers={"Cache-Control": "no-store"})

    async def _body(self, request: web.Request) -> dict[str, Any] | web.Response:
        if request.content_type != "application/json":
            return _error(415, "malformed", "send application/json")
        if request.match_info["cell"] not in self.hub.cells:
            return _error(404, "unknown_cell", f"no cell {request.match_info['cell']!r} seen")
        try:
            body = await request.json()
        except ValueError:
            return _error(400, "malformed", "the body is not JSON")
        return body if isinstance(body, dict) else _error(400, "malformed", "not an object")

    def _put_estop(self, cell_id: str, engaged: bool) -> None:
        payload = json.dumps({"engaged": engaged, "reason": "dashboard"}).encode()
        self.session.put(keys.key(cell_id, keys.ROBOT_ESTOP), payload,
                         encoding="application/json")

    async def engage(self, request: web.Request) -> web.Response:
        """Engage the cell's e-stop, at once, no question asked."""
        body = await self._body(request)
        if isinstance(body, web.Response):
            return body
        cell_id = request.match_info["cell"]
        self._put_estop(cell_id, True)
        logger.warning("e-stop engaged on cell %s from the dashboard (%s)", cell_id,
                       request.remote)
        return web.json_response({"ok": True})

    async def release(self, request: web.Request) -> web.Response:
        """Release the cell's e-stop: only confirmed, and never under TLS (control's right)."""
        body = await self._body(request)
        if isinstance(body, web.Response):
            return body
        if self.settings.tls:
            return _error(403, "forbidden", "with TLS only the control role releases the "
                                            "e-stop (robot/estop/release)")
        if body.get("confirm") is not True:
            return _error(400, "confirm_required", "a release must be confirmed")
        cell_id = request.match_info["cell"]
        self._put_estop(cell_id, False)
        logger.warning("e-stop released on cell %s from the dashboard (%s)", cell_id,
                       request.remote)
        return web.json_response({"ok": True})


def bind(host: str, port: int) -> socket.socket:
    """The dashboard's listening socket (OSError when the port is taken)."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


async def serve(dashboard: Dashboard, sock: socket.socket, stopped: asyncio.Future[None]) -> None:
    """Serve the dashboard on `sock` until `stopped` is done."""
    runner = web.AppRunner(dashboard.app(), access_log=None, shutdown_timeout=SHUTDOWN_S)
    await runner.setup()
    site = web.SockSite(runner, sock)
    await site.start()
    host, port = sock.getsockname()[:2]
    logger.info("dashboard on http://%s:%d/", host, port)
    try:
        await stopped
    finally:
        await runner.cleanup()
