"""Fair service on the live page: a flooding client cannot take another session's control time,
frames beyond the rate are dropped and counted, and time the loop loses is counted."""

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import pytest
from teleop_helpers import RunningServer
from test_teleop import _recv

import jaxmobman as jm
from jaxmobman.apps.teleop.rate_limit import FrameBudget
from jaxmobman.apps.teleop.server import TeleopServer

FLOOD = str(Path(__file__).with_name("flood_client.py"))


def test_the_frame_budget_admits_the_burst_then_the_rate():
    budget = FrameBudget(rate=10.0, burst=3, now=0.0)
    assert [budget.admit(0.0) for _ in range(4)] == [True, True, True, False]
    assert budget.dropped == 1 and budget.wait(0.0) == pytest.approx(0.1)
    assert not budget.admit(0.05) and budget.admit(0.1)  # one frame per 1/rate
    assert [budget.admit(10.0) for _ in range(4)] == [True, True, True, False]  # the burst never grows past 3
    assert budget.dropped == 3
    for bad in ({"rate": 0.0, "burst": 1}, {"rate": float("nan"), "burst": 1}, {"rate": 5.0, "burst": 0}):
        with pytest.raises(ValueError, match=r"rate|burst"):
            FrameBudget(now=0.0, **bad)


async def _steps_during(url: str, seconds: float) -> tuple[int, int, float]:
    """A well-behaved session's (steps, missed deadlines, wall seconds) over ``seconds``."""
    async with aiohttp.ClientSession() as http, http.ws_connect(url + "/ws") as ws:
        await _recv(ws, "welcome")
        first = await _recv(ws, "state")
        t0 = time.monotonic()
        await ws.send_str(json.dumps({"v": 1, "type": "joystick", "x": 0.5, "y": 0.0}))
        last = first
        while time.monotonic() - t0 < seconds:
            last = await _recv(ws, "state")
        return last["step"] - first["step"], last["missed_deadlines"] - first["missed_deadlines"], time.monotonic() - t0


@pytest.mark.parametrize("frame", ["x", json.dumps({"v": 1, "type": "joystick", "x": 0.9, "y": 0.0})])
def test_a_flooding_client_cannot_starve_another_session(tmp_path, frame):
    """What the flood may take is bounded by the budget, not by the machine's speed: the server
    reads at most the burst and two frames per 1/rate from it (one admitted, one dropped and
    waited on), where it read every frame before (about 10^5 a second). The other session is
    served meanwhile; how fast depends on the machine's load, so it is measured by
    ``benchmarks/teleop_flood.py`` (398 of 398 steps under either flood), not asserted here, and
    the counting of lost time is tested below on a stall of known length."""
    # Bursts of 10: the flood is closed after 100 dropped frames, about a second into it.
    rate, burst = 100.0, 10
    server = TeleopServer(
        jm.KinematicPlant(), record_dir=tmp_path, max_sessions=2, log=lambda s: None, frame_burst=burst
    )
    with RunningServer(server) as rs:
        # The flood comes from another process, as from another tab or program. It floods until
        # it is closed, for at most 30 s: on a loaded machine the server reads it more slowly, so
        # its hundred dropped frames can take longer than the second they take here (a flood of
        # at most 5 s was once never closed in a loaded run of the whole suite).
        t0 = time.monotonic()
        flood = subprocess.Popen(
            [sys.executable, FLOOD, rs.url + "/ws", "30", frame], stdout=subprocess.PIPE, text=True
        )
        time.sleep(1.0)
        steps, _, wall = asyncio.run(_steps_during(rs.url, 3.0))
        out, _ = flood.communicate(timeout=60)
        flood_s = time.monotonic() - t0
        dropped, closed, admitted = server.dropped_frames, server.closed_floods, server.admitted_frames
    flooded = json.loads(out)
    read_from_flood = admitted - 1 + dropped  # the other session sent one frame
    assert read_from_flood <= burst + 2 * rate * flood_s, (read_from_flood, flood_s)
    assert flooded["sent"] > 10 * read_from_flood > 0, flooded  # most of the flood never left the client's buffers
    assert flooded["rate_limited"] == 1  # told once, then counted...
    assert closed == 1 and flooded["closed"] == 1008  # ...and a flood is closed, freeing its slot
    assert 0 < steps <= wall / 0.01 + 5  # served meanwhile (how fast depends on the machine's load)


def test_time_the_loop_loses_is_counted_as_missed_deadlines(tmp_path):
    server = TeleopServer(jm.KinematicPlant(), record_dir=tmp_path, max_sessions=1, log=lambda s: None)
    make = server.new_session

    def stalling_session():
        session = make()
        step = session.step

        def step_with_a_stall():
            if session.step_count == 30:
                time.sleep(0.5)  # 50 control periods
            return step()

        session.step = step_with_a_stall
        return session

    server.new_session = stalling_session

    async def main():
        async with aiohttp.ClientSession() as http, http.ws_connect(rs.url + "/ws") as ws:
            await _recv(ws, "welcome")
            state = await _recv(ws, "state")
            while state["step"] < 150:
                state = await _recv(ws, "state")
            return state

    with RunningServer(server) as rs:
        state = asyncio.run(main())
    assert 40 <= state["lost_periods"] <= 55, state["lost_periods"]  # the 0.5 s stall, less the catch-up
    assert state["missed_deadlines"] >= state["lost_periods"] + 1
    # (Whether steps taken plus periods lost account for the wall time is a measure of the machine's
    # load, not of the server: benchmarks/teleop_flood.py measures it.)
