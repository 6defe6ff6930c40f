"""The live server, second round: half-sent requests, a server on every address, port 0,
recordings started at once, aiohttp's own error replies. Every connection is to this machine's
loopback range (127.0.0.0/8); a LAN address of the machine is checked through the policy, with
no traffic to it."""

import asyncio
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import aiohttp
import pytest
from teleop_helpers import StartedServer
from test_teleop import _recv

import jaxmobman as jm
from jaxmobman.apps.teleop.origin import SECURITY_HEADERS, OriginPolicy, machine_addresses
from jaxmobman.apps.teleop.server import TeleopServer, urls

TOKEN = "a-token-of-twenty-four-c"


def _server(tmp_path, **options):
    return TeleopServer(jm.KinematicPlant(), record_dir=tmp_path / "rec", log=lambda s: None, **options)


def _raw(address, port, payload: bytes, timeout=5.0) -> bytes:
    """What the server answers ``payload`` with, up to its closing the connection."""
    with socket.create_connection((address, port), timeout=timeout) as s:
        s.sendall(payload)
        chunks = []
        while True:
            try:
                data = s.recv(65536)
            except (ConnectionResetError, TimeoutError):
                break
            if not data:
                break
            chunks.append(data)
    return b"".join(chunks)


def test_half_sent_requests_are_closed_after_the_header_timeout(tmp_path):
    with StartedServer(_server(tmp_path), header_timeout=1.0) as rs:
        sockets = []
        for _ in range(200):
            s = socket.create_connection(("127.0.0.1", rs.port), timeout=10)
            s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")  # never finished
            sockets.append(s)
        t0 = time.monotonic()
        closed = 0
        for s in sockets:
            try:
                closed += s.recv(1) == b""
            except ConnectionResetError:
                closed += 1
            s.close()
        waited = time.monotonic() - t0
        assert closed == len(sockets)
        assert waited < 8, f"closed after {waited:.1f} s"
        # A whole request is still served.
        assert _raw("127.0.0.1", rs.port, b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")[
            :12
        ] == (b"HTTP/1.1 200")


def test_aiohttp_s_own_400_replies_carry_the_protective_headers(tmp_path):
    with StartedServer(_server(tmp_path)) as rs:
        reply = _raw("127.0.0.1", rs.port, b"NOT A REQUEST\r\n\r\n").decode("latin1")
    head = reply.split("\r\n\r\n")[0]
    assert re.match(r"HTTP/1\.[01] 400", head), head
    for name, value in SECURITY_HEADERS.items():
        assert f"{name}: {value}" in head, name


def test_a_server_on_every_address_serves_the_url_it_prints_and_its_own_addresses(tmp_path):
    policy = OriginPolicy("0.0.0.0")
    with StartedServer(_server(tmp_path, token=TOKEN, origin_policy=policy), host="0.0.0.0", port=0) as rs:
        assert rs.port != 0
        printed = urls(rs.server, "0.0.0.0", rs.port)
        assert printed[0] == f"http://127.0.0.1:{rs.port}/?token={TOKEN}"
        assert all(u.endswith(f":{rs.port}/?token={TOKEN}") for u in printed)

        async def get(address, host_header, token=True):
            query = f"?token={TOKEN}" if token else ""
            async with aiohttp.ClientSession() as http:
                async with http.get(f"http://{address}:{rs.port}/{query}", headers={"Host": host_header}) as r:
                    return r.status, await r.text()

        # 127.0.0.2: an address of this machine that is not a loopback name (as a LAN address is not).
        assert asyncio.run(get("127.0.0.2", f"127.0.0.2:{rs.port}"))[0] == 200
        assert asyncio.run(get("127.0.0.1", f"127.0.0.1:{rs.port}"))[0] == 200
        assert asyncio.run(get("127.0.0.2", f"127.0.0.2:{rs.port}", token=False))[0] == 403
        status, text = asyncio.run(get("127.0.0.2", f"rebound.example:{rs.port}"))
        assert status == 403 and "is not this server" in text
        # A Host naming one address while the request reached another is refused.
        assert asyncio.run(get("127.0.0.2", f"127.0.0.3:{rs.port}"))[0] == 403
    # The machine's own LAN addresses, as the request would reach them (checked without traffic).
    for address in machine_addresses():
        assert policy.refusal(f"{address}:8765", f"http://{address}:8765", local_address=address) is None
        assert policy.refusal(f"{address}:8765", None, local_address="127.0.0.1") is not None
    named = OriginPolicy("0.0.0.0", public_names=["robot-lab.local"])
    assert named.refusal("robot-lab.local:8765", "http://robot-lab.local:8765") is None
    with pytest.raises(ValueError, match="--public-name"):
        OriginPolicy("0.0.0.0", public_names=["http://x/"])


def test_teleop_on_port_0_prints_the_port_it_got_and_a_url_that_works(tmp_path):
    env = dict(os.environ, JAXMOBMAN_HOST_DEVICES="1", PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)
    args = ["teleop", "--host", "0.0.0.0", "--port", "0", "--record-dir", str(tmp_path / "rec")]
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxmobman.cli", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    try:
        lines, deadline = [], time.monotonic() + 120
        while time.monotonic() < deadline:
            line = proc.stdout.readline().decode()
            assert line, "".join(lines)
            lines.append(line)
            if "teleop: open" in line:
                break
        url = re.search(r"teleop: open (\S+)", "".join(lines)).group(1)
        port = int(re.search(r":(\d+)/", url).group(1))
        assert url.startswith("http://127.0.0.1:") and port != 0 and "?token=" in url

        async def get():
            async with aiohttp.ClientSession() as http, http.get(url) as r:
                return r.status

        assert asyncio.run(get()) == 200
    finally:
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0].decode()
    assert proc.returncode == 0, out
    assert "Traceback" not in out


def test_recordings_started_at_once_never_pass_the_limit(tmp_path):
    server = _server(tmp_path, max_recordings=2, max_sessions=4)
    with StartedServer(server) as rs:

        async def one(http):
            async with http.ws_connect(f"http://127.0.0.1:{rs.port}/ws") as ws:
                await _recv(ws, "welcome")
                await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "start"}))
                while True:
                    msg = json.loads((await ws.receive(timeout=10)).data)
                    if msg["type"] in ("recording", "error"):
                        break
                outcome = msg["type"]
                if outcome == "recording":
                    await asyncio.sleep(0.2)
                    await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "stop"}))
                    await _recv(ws, "recorded")
                return outcome, msg.get("error")

        async def main():
            async with aiohttp.ClientSession() as http:
                return await asyncio.gather(*(one(http) for _ in range(4)))

        outcomes = asyncio.run(main())
    assert sorted(o for o, _ in outcomes) == ["error", "error", "recording", "recording"], outcomes
    assert all("--max-recordings" in e for o, e in outcomes if o == "error")
    assert len(list((tmp_path / "rec").glob("*.npz"))) == 2
