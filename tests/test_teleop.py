"""The teleoperation server: its protocol against a running server, bad messages, sessions, and the
recording's replay."""

import asyncio
import json
import time

import aiohttp
import numpy as np
import pytest
from teleop_helpers import RunningServer

import jaxmobman as jm
from jaxmobman.apps.teleop import protocol
from jaxmobman.apps.teleop.server import TeleopServer
from jaxmobman.apps.teleop.session import LiveSession
from jaxmobman.sim.scenario import load_scenarios


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    server = TeleopServer(
        jm.KinematicPlant(), record_dir=tmp_path_factory.mktemp("recordings"), max_sessions=2, log=lambda s: None
    )
    with RunningServer(server) as rs:
        yield rs


async def _recv(ws, kind, timeout=10.0):
    """The next message of type ``kind`` (skipping others)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = await ws.receive(timeout=end - time.monotonic())
        if msg.type != aiohttp.WSMsgType.TEXT:
            raise AssertionError(f"socket closed or not text: {msg.type} {msg.data!r} {msg.extra!r}")
        data = json.loads(msg.data)
        if data["type"] == kind:
            return data
    raise AssertionError(f"no {kind} message within {timeout} s")


async def _state_at(ws, t_min, timeout=20.0):
    """The first state of simulated time >= ``t_min`` (states queue up while a test sleeps)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        state = await _recv(ws, "state", timeout=end - time.monotonic())
        if state["t"] >= t_min:
            return state
    raise AssertionError(f"no state at t >= {t_min}")


def _run(coro):
    return asyncio.run(coro)


def test_page_and_assets_are_served_from_the_package(running):
    async def main():
        async with aiohttp.ClientSession() as http:
            async with http.get(running.url + "/") as r:
                html = await r.text()
                assert r.status == 200 and '<canvas id="world"' in html
                assert "http://" not in html and "https://" not in html  # nothing fetched from elsewhere
            for name in ("app.js", "style.css"):
                async with http.get(running.url + "/static/" + name) as r:
                    assert r.status == 200 and len(await r.read()) > 500
            async with http.get(running.url + "/static/../../cli.py") as r:
                assert r.status == 404
            async with http.get(running.url + "/health") as r:
                health = await r.json()
                assert health["protocol"] == protocol.VERSION and health["max_sessions"] == 2

    _run(main())


def test_joystick_messages_move_the_robot_and_states_stream(running):
    async def main():
        async with aiohttp.ClientSession() as http, http.ws_connect(running.url + "/ws") as ws:
            welcome = await _recv(ws, "welcome")
            assert welcome["v"] == protocol.VERSION and welcome["tier"] == "kinematic"
            first = await _recv(ws, "state")
            await ws.send_str(json.dumps({"v": 1, "type": "joystick", "x": 1.0, "y": 0.0}))
            state = await _state_at(ws, first["t"] + 1.5)
            moved = state["xi"][0] - first["xi"][0]
            assert moved > 0.15, moved  # 0.3 m/s to the right for about 1.5 s, filtered
            assert state["speed_cmd"] == pytest.approx(welcome["max_speed"])
            # The simulated clock is the steps taken; whether it keeps up with the wall clock is
            # measured by benchmarks/teleop_latency.py, not asserted on a loaded test machine.
            steps = state["step"] - first["step"]
            assert steps > 0 and state["t"] - first["t"] == pytest.approx(steps * welcome["dt"], rel=1e-6)

    _run(main())


BAD_MESSAGES = [
    ("not json", "not JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"v": 1, "type": "fly"}', "expected one of"),
    ('{"type": "joystick", "x": 0, "y": 0}', "protocol version"),
    ('{"v": 2, "type": "joystick", "x": 0, "y": 0}', "protocol version"),
    ('{"v": 1, "type": "joystick", "x": NaN, "y": 0}', "NaN"),
    ('{"v": 1, "type": "joystick", "x": Infinity, "y": 0}', "NaN and infinities"),
    ('{"v": 1, "type": "joystick", "x": 1e400, "y": 0}', "not finite"),
    ('{"v": 1, "type": "joystick", "x": 3.0, "y": 0}', "expected |x| <= 1"),
    ('{"v": 1, "type": "joystick", "x": 0.9, "y": 0.9}', "outside the unit disc"),
    ('{"v": 1, "type": "joystick", "x": "fast", "y": 0}', "expected a number"),
    ('{"v": 1, "type": "joystick", "x": true, "y": 0}', "expected a number"),
    ('{"v": 1, "type": "joystick", "x": 0.1}', "missing field 'y'"),
    ('{"v": 1, "type": "pause", "paused": "yes"}', "expected true or false"),
    ('{"v": 1, "type": "add_obstacle", "x": 1e9, "y": 0}', "expected |x| <= 100"),
    ('{"v": 1, "type": "remove_obstacle", "index": -3}', "expected a slot number"),
    ('{"v": 1, "type": "record", "action": "rewind"}', "expected 'start' or 'stop'"),
    ('{"v": 1, "type": "joystick", "x": 0, "y": 0, "pad": "' + "x" * 2000 + '"}', "the limit is 1024"),
]


def test_bad_messages_are_refused_and_never_reach_the_controller(running):
    async def main():
        async with aiohttp.ClientSession() as http, http.ws_connect(running.url + "/ws") as ws:
            await _recv(ws, "welcome")
            session = list(running.server.sessions.values())[-1]
            for text, expected in BAD_MESSAGES:
                await ws.send_str(text)
                error = await _recv(ws, "error")
                assert expected in error["error"], (text[:60], error)
                assert np.all(session.joystick == 0.0)  # nothing reached the set-point
            await ws.send_bytes(b"\x00\x01")
            assert "binary" in (await _recv(ws, "error"))["error"]
            await ws.send_str('{"v": 1, "type": "add_obstacle", "x": ' + str(session.row[2]) + ', "y": 0.0}')
            assert "on the platform" in (await _recv(ws, "error"))["error"]
            # Still answering: a valid message takes effect.
            await ws.send_str(json.dumps({"v": 1, "type": "joystick", "x": 0.0, "y": -0.5}))
            for _ in range(50):
                state = await _recv(ws, "state")
                if state["xi_dot_cmd"][1] < 0:
                    break
            assert state["xi_dot_cmd"][1] == pytest.approx(-0.5 * session.max_speed)

    _run(main())


def test_tabs_get_separate_robots_a_full_server_refuses_and_a_closed_tab_frees_its_slot(running):
    async def main():
        async with aiohttp.ClientSession() as http:
            a = await http.ws_connect(running.url + "/ws")
            b = await http.ws_connect(running.url + "/ws")
            wa, wb = await _recv(a, "welcome"), await _recv(b, "welcome")
            assert wa["session"] != wb["session"]
            await a.send_str(json.dumps({"v": 1, "type": "joystick", "x": 0.0, "y": 1.0}))
            sa = await _state_at(a, 0.8)
            sb = await _state_at(b, 0.8)
            assert sa["xi_dot_cmd"][1] > 0 and sb["xi_dot_cmd"] == [0.0, 0.0]  # only a's robot is driven
            c = await http.ws_connect(running.url + "/ws")
            refusal = await _recv(c, "error")
            assert "server full" in refusal["error"]
            closing = await c.receive(timeout=5)
            assert closing.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
            assert c.close_code == 1013
            await a.close()
            await b.close()
            for _ in range(50):
                if not running.server.sessions:
                    break
                await asyncio.sleep(0.05)
            assert running.server.sessions == {}
            d = await http.ws_connect(running.url + "/ws")  # the slots are free again
            await _recv(d, "welcome")
            await d.close()

    _run(main())


def test_a_recorded_session_replays_to_the_same_path(running):
    async def main():
        async with aiohttp.ClientSession() as http, http.ws_connect(running.url + "/ws") as ws:
            await _recv(ws, "welcome")
            await ws.send_str(json.dumps({"v": 1, "type": "add_obstacle", "x": 2.0, "y": 1.2}))
            await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "start"}))
            await _recv(ws, "recording")
            await ws.send_str(json.dumps({"v": 1, "type": "add_obstacle", "x": 3.0, "y": 3.0}))
            assert "not while recording" in (await _recv(ws, "error"))["error"]
            for x, y in ((1.0, 0.0), (0.6, 0.6), (0.0, -1.0), (-0.7, 0.2)):
                await ws.send_str(json.dumps({"v": 1, "type": "joystick", "x": x, "y": y}))
                await asyncio.sleep(0.4)
            await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "stop"}))
            return await _recv(ws, "recorded")

    recorded = _run(main())
    assert recorded["steps"] > 100
    path = running.server.record_dir / recorded["path"]  # named relative to the record folder
    scenario = load_scenarios(path)
    assert scenario.batch_size == 1 and scenario.horizon == recorded["steps"]
    mission = int(np.asarray(jm.paper_scenario().obstacle_mask).sum())
    assert int(np.asarray(scenario.obstacle_mask).sum()) == mission + 1  # the mission's and the one added
    with np.load(path) as data:
        live_q, live_xi = data["live_q"][0], data["live_xi"][0]
    traj = jm.rollout(jm.KinematicPlant(), jm.PaperController(), jm.Robot(), jm.Gains(), scenario[0])
    # The live loop and the replay run the same step on the same set-points: the same path.
    np.testing.assert_allclose(np.asarray(traj.xi), live_xi, atol=1e-5)
    np.testing.assert_allclose(np.asarray(traj.q), live_q, atol=1e-5)
    assert np.ptp(live_xi[:, 0]) > 0.1  # the robot did move


def test_the_state_reports_the_latest_step_time_and_the_99th_percentile_of_the_last_thousand():
    session = LiveSession(jm.KinematicPlant())
    session.step()
    times = np.linspace(0.001, 0.1, 1200)  # more than the thousand kept
    session.latencies.clear()
    session.latencies.extend(times)
    state = session.state()
    assert state["step_s"] == pytest.approx(0.1)
    assert state["step_p99_s"] == pytest.approx(np.percentile(times[-1000:], 99))


def test_the_session_refuses_obstacle_edits_it_cannot_do():
    session = LiveSession(jm.KinematicPlant())
    for k in range(16):
        session.remove_obstacle(index=k)
    assert "no obstacle" in session.remove_obstacle(1.0, 1.0)
    for k in range(16):
        assert session.add_obstacle(3.0 + k, 5.0) is None
    assert "slots are taken" in session.add_obstacle(-3.0, -5.0)
    assert session.remove_obstacle(3.0, 5.2) is None  # the nearest, within the pick radius
    assert "holds no obstacle" in session.remove_obstacle(index=0)
    assert "holds no obstacle" in session.remove_obstacle(index=99)
