"""Hostile use of the live page's recordings: unique names, limits, reset, relative paths."""

import asyncio
import json

import aiohttp
import pytest
from teleop_helpers import RunningServer
from test_teleop import _recv

import jaxmobman as jm
from jaxmobman.apps.teleop.server import TeleopServer
from jaxmobman.sim.scenario import load_scenarios


@pytest.fixture(scope="module")
def limited(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recordings")
    server = TeleopServer(jm.KinematicPlant(), record_dir=folder, max_recordings=2, log=lambda s: None)
    with RunningServer(server) as rs:
        yield rs


def _send(ws, **fields):
    return ws.send_str(json.dumps({"v": 1, **fields}))


def test_reset_saves_the_recording_and_the_limit_is_an_error(limited):
    async def main():
        async with aiohttp.ClientSession() as http, http.ws_connect(limited.url + "/ws") as ws:
            await _recv(ws, "welcome")
            names = []
            for end in ({"type": "reset"}, {"type": "record", "action": "stop"}):
                await _send(ws, type="record", action="start")
                await _recv(ws, "recording")
                await _send(ws, type="joystick", x=0.5, y=0.0)
                await asyncio.sleep(0.3)
                await _send(ws, **end)  # a reset during a recording saves it: nothing is thrown away
                names.append((await _recv(ws, "recorded"))["path"])
            await _send(ws, type="record", action="start")
            return names, (await _recv(ws, "error"))["error"]

    names, error = asyncio.run(main())
    folder = limited.server.record_dir
    assert len(set(names)) == 2 and all(
        "/" not in n and n.startswith(f"session-{limited.server.run_id}") for n in names
    )
    for name in names:
        assert load_scenarios(folder / name).horizon >= 2
    assert "--max-recordings" in error


def test_a_restarted_server_never_overwrites_earlier_recordings(limited):
    folder = limited.server.record_dir
    before = {p.name: p.read_bytes() for p in folder.glob("*.npz")}
    again = TeleopServer(jm.KinematicPlant(), record_dir=folder, log=lambda s: None)
    assert again.run_id != limited.server.run_id
    for sid in (1, 2):
        assert not again.recording_path(sid).exists()
    (folder / again.recording_path(1).name).write_bytes(b"taken")  # even a name taken meanwhile is skipped
    assert again.recording_path(1).name not in before
    assert {p.name: p.read_bytes() for p in folder.glob("*.npz") if p.name in before} == before
    with pytest.raises(ValueError, match="max_recordings"):
        TeleopServer(jm.KinematicPlant(), record_dir=folder, max_recordings=0)
