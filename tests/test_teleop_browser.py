"""End to end in headless Chromium: load the page, drag the joystick, see the robot move on the
canvas, record, and replay the saved scenario file to the same path.

Needs Debian's ``chromium`` (``make test-marked`` installs it: ``make browser``) and Playwright (a dev
dependency), which drives that browser; nothing is downloaded. The screenshot is written to
``$JAXMOBMAN_ARTIFACTS`` (default ``runs/test-artifacts``) as ``teleop.png``.
"""

import io
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from teleop_helpers import RunningApp, RunningServer

import jaxmobman as jm
from jaxmobman.apps.teleop.server import TeleopServer
from jaxmobman.sim.scenario import load_scenarios

pytestmark = pytest.mark.browser  # Chromium: `make test-marked` (make browser installs it)

CHROMIUM = os.environ.get("JAXMOBMAN_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(os.environ.get("JAXMOBMAN_ARTIFACTS", Path(__file__).resolve().parent.parent / "runs/test-artifacts"))
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _wait_for(page, expression: str, timeout: int = 30_000) -> None:
    """Poll ``expression`` in the page until it is true (ms). Playwright's ``wait_for_function``
    evaluates its predicate with ``eval``, which the page's Content-Security-Policy forbids;
    ``page.evaluate`` is not subject to it, so the page is tested under its real policy."""
    end = time.monotonic() + timeout / 1000
    while not page.evaluate(expression):
        if time.monotonic() > end:
            raise AssertionError(f"not true within {timeout} ms: {expression}")
        page.wait_for_timeout(50)


def _canvas_pixels(page) -> np.ndarray:
    import matplotlib.image as mpimg

    return mpimg.imread(io.BytesIO(page.locator("#world").screenshot()), format="png")[..., :3]


def test_drive_record_and_replay_in_a_browser(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"no Chromium at {CHROMIUM}: run `make browser` (apt-get install chromium), or set JAXMOBMAN_CHROMIUM"
        )

    from playwright.sync_api import sync_playwright

    server = TeleopServer(jm.KinematicPlant(), record_dir=tmp_path, max_sessions=2, log=lambda s: None)
    with RunningServer(server) as rs, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1180, "height": 860})
            errors = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(rs.url + "/")
            _wait_for(page, "window.teleop.connected && window.teleop.statesReceived > 5", 20_000)
            before = _canvas_pixels(page)
            start = page.evaluate("window.teleop.lastState")

            # Click the view to add an obstacle (away from the robot), then record.
            box = page.locator("#world").bounding_box()
            page.mouse.click(box["x"] + 60, box["y"] + 60)
            _wait_for(page, f"window.teleop.lastState.obstacles.length === {len(start['obstacles']) + 1}")
            page.click("#record")
            _wait_for(page, "window.teleop.lastState.recording === true")

            # Drag the joystick right, hold, then up-left, hold, release.
            stick = page.locator("#joystick").bounding_box()
            cx, cy = stick["x"] + stick["width"] / 2, stick["y"] + stick["height"] / 2
            radius = stick["width"] / 2 - 10
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx + radius, cy, steps=8)
            page.wait_for_timeout(1500)
            page.mouse.move(cx - 0.5 * radius, cy - 0.7 * radius, steps=8)
            page.wait_for_timeout(1000)
            page.mouse.up()
            # The arrow keys drive too.
            page.keyboard.down("ArrowDown")
            _wait_for(page, "window.teleop.lastState.xi_dot_cmd[1] < 0", 5_000)
            page.wait_for_timeout(500)
            page.keyboard.up("ArrowDown")
            _wait_for(page, "Math.abs(window.teleop.lastState.xi_dot_cmd[1]) < 1e-9", 5_000)

            moved = page.evaluate("window.teleop.lastState")
            distance = np.hypot(moved["xi"][0] - start["xi"][0], moved["xi"][1] - start["xi"][1])
            assert distance > 0.15, distance
            after = _canvas_pixels(page)
            changed = np.mean(np.any(np.abs(after - before) > 0.1, axis=-1))
            assert changed > 0.005, changed  # the robot and its paths moved on the canvas

            page.click("#record")
            _wait_for(page, "window.teleop.lastRecorded !== null", 10_000)
            recorded = page.evaluate("window.teleop.lastRecorded")
            assert page.evaluate("window.teleop.framesDrawn") > 60
            ARTIFACTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "teleop.png"))
            assert not errors, errors
        finally:
            browser.close()

    path = tmp_path / recorded["path"]  # named relative to the record folder
    scenario = load_scenarios(path)
    assert scenario.horizon == recorded["steps"] > 200
    with np.load(path) as data:
        live_xi = data["live_xi"][0]
    traj = jm.rollout(jm.KinematicPlant(), jm.PaperController(), jm.Robot(), jm.Gains(), scenario[0])
    np.testing.assert_allclose(np.asarray(traj.xi), live_xi, atol=1e-5)
    assert np.ptp(live_xi, axis=0).max() > 0.15


def test_a_page_from_another_origin_cannot_connect(tmp_path):
    """A page served from another local port (another site to the browser) opens a WebSocket to the
    teleop server: the handshake is refused, no session is created, and the server counts it."""
    if not Path(CHROMIUM).exists():
        pytest.fail(
            f"no Chromium at {CHROMIUM}: run `make browser` (apt-get install chromium), or set JAXMOBMAN_CHROMIUM"
        )
    from aiohttp import web
    from playwright.sync_api import sync_playwright

    server = TeleopServer(jm.KinematicPlant(), record_dir=tmp_path, max_sessions=2, log=lambda s: None)
    with RunningServer(server) as rs:
        script = f"""
          window.result = "pending";
          const ws = new WebSocket("ws://127.0.0.1:{rs.port}/ws");
          ws.onmessage = (e) => {{ window.result = "message: " + e.data.slice(0, 40); }};
          ws.onerror = () => {{ if (window.result === "pending") window.result = "error"; }};
          ws.onclose = () => {{ if (window.result === "pending") window.result = "closed"; }};
        """
        page_html = f"<!doctype html><title>another site</title><script>{script}</script>"

        async def index(request):
            return web.Response(text=page_html, content_type="text/html")

        other = web.Application()
        other.router.add_get("/", index)
        with RunningApp(other) as evil, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            try:
                page = browser.new_page()
                page.goto(evil.url + "/")
                _wait_for(page, "window.result !== 'pending'", 10_000)
                result = page.evaluate("window.result")
            finally:
                browser.close()
    assert result in ("error", "closed"), result
    assert server.refused_origin >= 1
    assert not server.sessions
