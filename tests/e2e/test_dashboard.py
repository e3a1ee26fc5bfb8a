"""`cell dashboard` driven in a real headless Chromium during a `cell run` (issue 14).

The dashboard starts before the cell (the page says no cell is on the bus), then a
4-pellet run clears its scene while the page is watched as a person would: the frame
changes, the tree shows a running node, the counts go up to 4. Its e-stop button is
pressed, and a plain Zenoh subscriber sees `robot/state` go to `estop`; a release that is
cancelled leaves it engaged, a confirmed one lets the run finish. A second cell's token
brings up the selector; when the run ends, the page shows its peers gone within 2 s.
The screenshot of the README (docs/dashboard.png) is taken mid-run.

Chromium is Debian's (`make test` installs it), driven by playwright through its
executable: no browser is downloaded.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cell.bus import keys
from cell.bus.session import open_session
from cell.config import BusSection
from tests.e2e.conftest import ROOT, cell_run_args, config_calibration, free_port

pytestmark = pytest.mark.e2e

CHROMIUM = shutil.which("chromium")
PELLETS, SEED = 4, 3
RUN_TIMEOUT_S = 300.0
READY_TIMEOUT_S = 30.0
ESTOP_REACTION_S = 5.0  # pressed -> robot/state mode estop seen (idle, the state comes at 1 Hz)
GONE_S = 2.0  # a peer's token gone -> the page shows it
SCREENSHOT = ROOT / "docs" / "dashboard.png"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


# -- the dashboard process and the browser --------------------------------------------------


@dataclass
class Dashboard:
    """A `cell dashboard` process, ready once it logged that it serves."""

    proc: subprocess.Popen[str]
    url: str
    log: Path
    ready: threading.Event = field(default_factory=threading.Event)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


def start_dashboard(tmp: Path, endpoint: str, *args: str) -> Dashboard:
    """`cell dashboard` on a free port joined to `endpoint`; returns once it serves."""
    port = free_port()
    log = tmp / "dashboard.log"
    argv = [sys.executable, "-m", "cell.cli", "dashboard", "--port", str(port),
            "--connect", endpoint, *args]
    proc = subprocess.Popen(argv, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    dash = Dashboard(proc, f"http://127.0.0.1:{port}/", log)

    def tee() -> None:  # the log to a file, and the moment it serves
        assert proc.stderr is not None
        with log.open("w") as out:
            for line in proc.stderr:
                out.write(line)
                out.flush()
                if "dashboard on" in line:
                    dash.ready.set()

    threading.Thread(target=tee, daemon=True).start()
    if not dash.ready.wait(READY_TIMEOUT_S):
        dash.stop()
        raise RuntimeError(f"the dashboard never served; log:\n{log.read_text()[-3000:]}")
    return dash


@contextlib.contextmanager
def browser_page(url: str) -> Iterator[Any]:
    """A page of Debian's headless Chromium (driven by playwright) open at `url`."""
    from playwright.sync_api import sync_playwright

    assert CHROMIUM is not None
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page(viewport={"width": 1360, "height": 900})
            page.goto(url)
            yield page
        finally:
            browser.close()


# -- a plain Zenoh watcher ------------------------------------------------------------------


@dataclass
class Watch:
    """`robot/state`, `events` and token changes of one cell, seen by a plain subscriber."""

    prefix: str
    state: dict[str, Any] | None = None
    states: int = 0  # robot/state samples so far
    events: list[dict[str, Any]] = field(default_factory=list)
    gone: dict[str, float] = field(default_factory=dict)  # component -> monotonic time
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_sample(self, sample: zenoh.Sample) -> None:
        suffix = str(sample.key_expr)[len(self.prefix):]
        if suffix not in (keys.ROBOT_STATE, keys.EVENTS):
            return
        data = json.loads(sample.payload.to_bytes())
        with self.cond:
            if suffix == keys.ROBOT_STATE:
                self.state, self.states = data, self.states + 1
            else:
                self.events.append(data)
            self.cond.notify_all()

    def on_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            name = str(sample.key_expr)[len(self.prefix) + len(keys.ALIVE) + 1:]
            with self.cond:
                self.gone[name] = time.monotonic()
                self.cond.notify_all()

    def wait(self, pred: Callable[[Watch], bool], timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred(self), timeout)


def mode(watch: Watch) -> str | None:
    return watch.state["mode"] if watch.state is not None else None


def log_tail(tmp: Path) -> str:
    parts = []
    for name in ("launcher.out", "dashboard.log", "logs/control.log", "logs/sim.log"):
        p = tmp / name
        if p.exists():
            parts.append(f"--- {name}\n{p.read_text(errors='replace')[-2000:]}")
    return "\n".join(parts)


def placed_at_least(page: Any, n: int, timeout_s: float) -> None:
    page.wait_for_function("n => Number(document.getElementById('placed').textContent) >= n",
                           arg=n, timeout=timeout_s * 1000)


def start_run(tmp: Path, endpoint: str, cell_id: str, calibration: Path,
              *sets: str) -> subprocess.Popen[bytes]:
    """`cell run` of the seeded 4-pellet bin scene on `endpoint`, its output in tmp."""
    args = cell_run_args(tmp, endpoint, calibration, f"cell.id={json.dumps(cell_id)}",
                         "placement.mode=bin", f"sim.pellets={PELLETS}", f"sim.seed={SEED}",
                         *sets)
    with (tmp / "launcher.out").open("wb") as out:
        return subprocess.Popen(args, cwd=tmp, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=ENV)


# -- the tests ------------------------------------------------------------------------------


def test_dashboard_watches_a_run_and_stops_it(tmp_path: Path) -> None:
    from playwright.sync_api import expect

    cell_id = f"dash-{os.getpid()}"
    prefix = f"cell/{cell_id}/"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    calibration = config_calibration(tmp_path / "calibration.json")
    dash = start_dashboard(tmp_path, endpoint)
    run: subprocess.Popen[bytes] | None = None
    try:
        with browser_page(dash.url) as page:
            # nobody on the bus yet: the page says so
            expect(page.locator("#nocell")).to_be_visible(timeout=10_000)
            expect(page.locator("#where")).to_contain_text("cell/*/**")

            run = start_run(tmp_path, endpoint, cell_id, calibration)
            started = time.monotonic()
            with open_session(BusSection(listen=[], connect=[endpoint])) as session:
                watch = Watch(prefix)
                session.declare_subscriber(prefix + "**", watch.on_sample)
                session.liveliness().declare_subscriber(prefix + keys.ALIVE + "/**",
                                                        watch.on_token)

                # the cell appears; its frame comes and changes; its tree runs
                expect(page.locator("#cell-name")).to_have_text(f"cell {cell_id}", timeout=60_000)
                expect(page.locator("#nocell")).to_be_hidden()
                frame = page.locator("#frame")
                expect(frame).to_have_attribute("data-version", re.compile("."), timeout=120_000)
                first = frame.get_attribute("data-version")
                page.wait_for_function(
                    "v => document.getElementById('frame').dataset.version !== v", arg=first,
                    timeout=60_000)
                assert page.evaluate("document.getElementById('frame').naturalWidth") == 640
                expect(page.locator(".node.running").first).to_be_visible(timeout=30_000)
                expect(page.locator(".chip.peer.alive[data-peer='controller']")).to_be_visible()

                # a second cell on the bus: the selector shows both
                token = session.liveliness().declare_token(f"cell/other-{os.getpid()}/alive/driver")
                expect(page.locator("#cell-pick")).to_be_visible(timeout=5_000)
                expect(page.locator("#cell option")).to_have_count(2)
                token.undeclare()
                expect(page.locator("#cell option", has_text="(gone)")).to_have_count(
                    1, timeout=5_000)

                # mid-run: pellets placed, their cycles charted, the screenshot of the README
                placed_at_least(page, 2, RUN_TIMEOUT_S)
                expect(page.locator("#cycles rect").first).to_be_visible(timeout=10_000)
                expect(page.locator("#events li").first).to_be_visible()
                expect(page.locator(".node.running").first).to_be_visible(timeout=30_000)
                page.screenshot(path=str(SCREENSHOT), full_page=True)

                # e-stop at once, seen by a plain subscriber
                page.click("#estop")
                pressed = time.monotonic()
                assert watch.wait(lambda w: mode(w) == "estop", ESTOP_REACTION_S), (
                    f"robot/state never went to estop\n{log_tail(tmp_path)}")
                print(f"\nestop seen {time.monotonic() - pressed:.3f} s after the click")
                expect(page.locator("#engaged")).to_be_visible(timeout=3_000)

                # a cancelled release leaves it engaged (the next states say so)
                page.click("#release")
                expect(page.locator("#confirm")).to_be_visible()
                page.click("#confirm-cancel")
                expect(page.locator("#confirm")).to_be_hidden()
                with watch.cond:
                    seen = watch.states
                assert watch.wait(lambda w: w.states > seen + 1, 5.0)
                assert mode(watch) == "estop"

                # a confirmed one lets the run go on
                page.click("#release")
                page.click("#confirm-release")
                assert watch.wait(lambda w: mode(w) not in (None, "estop"), 5.0), mode(watch)
                assert watch.wait(lambda w: any(e["kind"] == "resume" for e in w.events), 5.0)
                expect(page.locator("#engaged")).to_be_hidden(timeout=3_000)

                # the run finishes: 4 placed on the page; its peers go away, each shown gone
                # within 2 s of its token
                placed_at_least(page, PELLETS, RUN_TIMEOUT_S - (time.monotonic() - started))
                assert watch.wait(lambda w: "controller" in w.gone, 60.0), watch.gone
                left = GONE_S - (time.monotonic() - watch.gone["controller"])
                dead = page.locator(".chip.peer.dead[data-peer='controller']")
                expect(dead).to_be_visible(timeout=max(left, 0.001) * 1000)
                assert time.monotonic() - watch.gone["controller"] <= GONE_S
                rc = run.wait(timeout=max(RUN_TIMEOUT_S - (time.monotonic() - started), 10))
                assert rc == 0, f"cell run failed ({rc})\n{log_tail(tmp_path)}"
                report = json.loads((tmp_path / "report.json").read_text())
                assert report["totals"]["placed"] == PELLETS, report["totals"]
                expect(page.locator("#placed")).to_have_text(str(PELLETS))
                expect(page.locator("#gone")).to_be_visible(timeout=GONE_S * 1000)
                expect(page.locator("#nocell")).to_be_visible(timeout=GONE_S * 1000)
    finally:
        if run is not None and run.poll() is None:
            run.terminate()  # the launcher stops its children
            try:
                run.wait(timeout=15)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait(timeout=10)
        dash.stop()
    assert dash.proc.returncode == 0, log_tail(tmp_path)


def test_dashboard_port_in_use_is_one_line_and_exit_2(tmp_path: Path) -> None:
    """A dashboard port already taken: one line naming it, exit status 2, nothing served."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        done = subprocess.run(
            [sys.executable, "-m", "cell.cli", "dashboard", "--port", str(port), "--connect",
             f"tcp/127.0.0.1:{free_port()}"],
            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert str(port) in lines[0] and "in use" in lines[0], lines
