"""The dashboard's hub and web side on a real loopback bus (the browser test is in tests/e2e)."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from aiohttp.test_utils import TestClient, TestServer

from cell.bus import keys
from cell.bus.codec import JSON, encode
from cell.bus.messages import frame_message
from cell.bus.session import open_session
from cell.cli.dashboard.hub import CellWatch, Cursor, Hub, encode_jpeg
from cell.cli.dashboard.server import Dashboard, Settings
from cell.config import BusSection
from tests.e2e.conftest import free_port

TIMEOUT_S = 10.0


@contextmanager
def bus() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two sessions of a fresh loopback bus: the cell's side (listening) and the dashboard's."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusSection(listen=[endpoint]), listen=True) as cell, \
            open_session(BusSection(listen=[], connect=[endpoint]), role="dashboard") as dash:
        yield cell, dash


class Watched:
    """A hub on a session, and a way to wait until it holds what a test wants."""

    def __init__(self, session: zenoh.Session) -> None:
        self.hub = Hub()
        self.cond = threading.Condition()
        self.hub.listeners.append(self._changed)
        session.declare_subscriber("cell/*/**", self.hub.on_sample)
        session.liveliness().declare_subscriber("cell/*/alive/**", self.hub.on_token,
                                                history=True)

    def _changed(self) -> None:
        with self.cond:
            self.cond.notify_all()

    def wait(self, pred: Callable[[Hub], bool]) -> None:
        with self.cond:
            assert self.cond.wait_for(lambda: pred(self.hub), TIMEOUT_S)


def matched(pub: zenoh.Publisher) -> None:
    """Wait until the publisher has a subscriber on the other side."""
    seen = threading.Event()

    def on_match(status: Any) -> None:
        if status.matching:
            seen.set()

    listener = pub.declare_matching_listener(on_match)
    if pub.matching_status.matching:  # type: ignore[attr-defined]  # the stub says bool
        seen.set()
    assert seen.wait(TIMEOUT_S), "nobody subscribed"
    listener.undeclare()


def place_done(n: int) -> dict[str, Any]:
    return {"stamp": 1.0, "sim_time": 10.0 * n, "kind": "place.done", "mode": "bin",
            "breakdown_s": {"pick": 2.0, "place": 1.5, "capture": 0.25}}


def test_the_hub_follows_each_cells_tokens_samples_and_frames() -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (255, 0, 0)
    pixels, header = frame_message(rgb, 7, 1.0, np.eye(4))
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))  # as OpenCV writes
    assert ok
    with bus() as (cell, dash):
        watched = Watched(dash)
        with cell.liveliness().declare_token(keys.alive("a", "driver")):
            token_b = cell.liveliness().declare_token(keys.alive("b", "controller"))
            watched.wait(lambda h: h.summary() == [{"id": "a", "live": True},
                                                   {"id": "b", "live": True}])
            assert watched.hub.default_cell("b") == "b"
            assert watched.hub.default_cell("zz") == "a"

            events = cell.declare_publisher(keys.key("a", keys.EVENTS), encoding=JSON)
            image = cell.declare_publisher(keys.key("a", keys.CAMERA_IMAGE))
            overlay = cell.declare_publisher(keys.key("a", keys.PERCEPTION_OVERLAY),
                                             encoding="image/png")
            for pub in (events, image, overlay):
                matched(pub)
            events.put(encode({"stamp": 1.0, "kind": "error", "code": "grasp_failed"}))
            events.put(encode(place_done(1)))
            image.put(pixels, attachment=header)
            overlay.put(png.tobytes(), attachment=encode({"frame_id": 7}))
            a = watched.hub.cells["a"]
            watched.wait(lambda h: len(a.events) == 2 and len(a.images) == 2)

            delta = a.since(Cursor(), images=True)
            assert [e["kind"] for e in delta["events"]] == ["error", "place.done"]
            assert delta["cycles"] == [{"n": 1, "sim_time": 10.0, "mode": "bin", "total_s": 3.75,
                                        "breakdown_s": place_done(1)["breakdown_s"]}]
            assert delta["alive"] == {"driver": True}
            assert delta["images"]["camera"]["frame_id"] == 7
            for kind in ("camera", "overlay"):
                frame = a.image(kind)
                assert frame is not None
                jpeg = cv2.imdecode(np.frombuffer(frame.jpeg(), np.uint8), cv2.IMREAD_COLOR)
                assert jpeg is not None and jpeg.shape == (48, 64, 3)
                assert jpeg[10, 10, 2] > 200 and jpeg[10, 50, 2] < 50  # red stays red

            token_b.undeclare()  # the controller of b goes away
            watched.wait(lambda h: not h.cells["b"].live)
            assert watched.hub.cells["b"].alive == {"controller": False}
            assert watched.hub.cells["b"].gone_at is not None
            assert watched.hub.default_cell("b") == "a"  # the live one
        watched.wait(lambda h: not any(c["live"] for c in h.summary()))
        assert watched.hub.default_cell("x", current="a") == "a"  # its last state stays
        assert Hub().default_cell("demo") is None  # nobody ever seen


def test_a_page_gets_only_what_changed_and_frames_when_it_asks_for_them() -> None:
    watch = CellWatch("a")
    cursor = Cursor()
    watch.on_sample(keys.METRICS, encode({"placed": 1}), None)
    watch.on_sample(keys.PERCEPTION_OVERLAY, b"png", None)
    first = watch.since(cursor, images=False)
    assert first["metrics"] == {"placed": 1} and "images" not in first
    assert watch.since(cursor, images=False) == {}
    assert watch.since(cursor, images=True)["images"]["overlay"]["version"] > 0
    watch.on_sample(keys.METRICS, encode({"placed": 2}), None)
    watch.on_sample(keys.EVENTS, b"not json", None)  # dropped, nothing breaks
    assert watch.since(cursor, images=True) == {"metrics": {"placed": 2}}
    # robot/state comes at 20-100 Hz: the page hears of its mode and gripper when they change
    for q in (0.1, 0.2):
        state = {"stamp": q, "q": [q] * 7, "mode": "moving",
                 "gripper": {"width": 0.0501 + q / 1e4, "holding": False}}
        watch.on_sample(keys.ROBOT_STATE, encode(state), None)
        sent = watch.since(cursor, images=True)
        assert sent == ({"robot": {"mode": "moving", "gripper": {"width": 0.05,
                                                                  "holding": False}}}
                        if q == 0.1 else {})
    watch.on_sample(keys.ROBOT_STATE, encode({**state, "mode": "estop"}), None)
    assert watch.since(cursor, images=True)["robot"]["mode"] == "estop"


def test_a_frame_of_the_wrong_size_or_a_broken_png_is_refused() -> None:
    with pytest.raises(ValueError, match="rgb8"):
        encode_jpeg(b"\0" * 10, {"encoding": "rgb8", "width": 4, "height": 4})
    with pytest.raises(ValueError, match="decode"):
        encode_jpeg(b"not a png", {"encoding": "png"})


def test_the_estop_engages_at_once_and_releases_only_confirmed_never_under_tls() -> None:
    with bus() as (cell, dash):
        got: list[dict[str, Any]] = []
        cond = threading.Condition()

        def on_estop(sample: zenoh.Sample) -> None:
            with cond:
                got.append(json.loads(sample.payload.to_bytes()))
                cond.notify_all()

        cell.declare_subscriber(keys.key("a", keys.ROBOT_ESTOP), on_estop)
        matched(dash.declare_publisher(keys.key("a", keys.ROBOT_ESTOP)))
        hub = Hub()
        hub.cell("a")
        settings = Settings(preferred="a", where="cell/*/**", tls=False, frame_hz=2.0)

        async def calls(tls: bool) -> list[tuple[int, dict[str, Any]]]:
            app = Dashboard(hub, dash, Settings(**{**settings.__dict__, "tls": tls})).app()
            out = []
            async with TestClient(TestServer(app)) as client:
                for path, body in (("a/estop", {"engaged": True}), ("a/release", {}),
                                   ("a/release", {"confirm": True}), ("zz/estop", {})):
                    r = await client.post(f"/api/cell/{path}", json=body)
                    out.append((r.status, await r.json()))
                r = await client.post("/api/cell/a/estop", data="engaged")  # a form, not JSON
                out.append((r.status, await r.json()))
            return out

        replies = asyncio.run(calls(tls=False))
        assert [status for status, _ in replies] == [200, 400, 200, 404, 415]
        assert replies[1][1]["error"]["code"] == "confirm_required"
        with cond:
            assert cond.wait_for(lambda: len(got) == 2, TIMEOUT_S)
        assert got == [{"engaged": True, "reason": "dashboard"},
                       {"engaged": False, "reason": "dashboard"}]

        replies = asyncio.run(calls(tls=True))
        assert [status for status, _ in replies] == [200, 403, 403, 404, 415]
        assert "control" in replies[2][1]["error"]["message"]
        with cond:
            assert cond.wait_for(lambda: len(got) == 3, TIMEOUT_S)
        assert got[2] == {"engaged": True, "reason": "dashboard"}  # engaged, never released


def test_the_stream_says_hello_then_what_there_is() -> None:
    with bus() as (_cell, dash):
        hub = Hub()
        hub.cell("a").on_sample(keys.METRICS, encode({"placed": 3}), None)
        settings = Settings(preferred="a", where="cell/*/** on here", tls=False, frame_hz=2.0)

        async def read() -> list[dict[str, Any]]:
            app = Dashboard(hub, dash, settings).app()
            async with TestClient(TestServer(app)) as client:
                page = await client.get("/")
                assert page.status == 200 and "E-STOP" in await page.text()
                js = await client.get("/static/dashboard.js")
                assert js.status == 200
                r = await client.get("/api/stream")
                messages: list[dict[str, Any]] = []
                while len(messages) < 2:
                    line = (await r.content.readline()).decode().strip()
                    if line.startswith("data: "):
                        messages.append(json.loads(line[6:]))
                r.close()
                return messages

        hello, first = asyncio.run(read())
        assert hello["hello"]["where"] == "cell/*/** on here"
        assert first["cell"] == "a" and first["metrics"] == {"placed": 3}
        assert first["cells"] == [{"id": "a", "live": False}]
