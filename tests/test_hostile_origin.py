"""The live server refuses other web sites: ``Origin`` and ``Host`` checks on every request, and the
protective headers on its page (hardening issue, point 1)."""

import asyncio
import json

import aiohttp
import pytest
from teleop_helpers import RunningServer

import jaxmobman as jm
from jaxmobman.apps.teleop.origin import SECURITY_HEADERS, OriginPolicy, normalise_origin
from jaxmobman.apps.teleop.server import TeleopServer


@pytest.fixture(scope="module")
def running(tmp_path_factory):
    server = TeleopServer(
        jm.KinematicPlant(),
        record_dir=tmp_path_factory.mktemp("recordings"),
        max_sessions=2,
        origin_policy=OriginPolicy("127.0.0.1", ["http://allowed.example:9000"]),
        log=lambda s: None,
    )
    with RunningServer(server) as rs:
        yield rs


async def _handshake(url: str, headers: dict) -> tuple[int, str]:
    """Status of a WebSocket handshake with these headers (101 and the first message's type, or the
    refusal's status and body)."""
    async with aiohttp.ClientSession() as http:
        try:
            async with http.ws_connect(url + "/ws", headers=headers) as ws:
                msg = await ws.receive(timeout=10)
                return 101, json.loads(msg.data)["type"]
        except aiohttp.WSServerHandshakeError as exc:
            return exc.status, exc.message


@pytest.mark.parametrize(
    "headers",
    [
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Origin": "http://127.0.0.1:1"},  # another local port: another site
        {"Origin": "https://127.0.0.1"},
        {"Origin": "not an origin"},
        {"Host": "evil.example"},  # DNS rebinding: the page's own origin, a foreign name
        {"Host": "evil.example", "Origin": "http://evil.example"},
    ],
)
def test_a_handshake_from_another_site_is_refused(running, headers):
    before = running.server.refused_origin
    status, body = asyncio.run(_handshake(running.url, headers))
    assert status == 403, (status, body)
    assert running.server.refused_origin == before + 1
    assert not running.server.sessions  # no robot was created for it


@pytest.mark.parametrize(
    "headers",
    [
        {},  # a tool, not a web page
        {"Origin": "ORIGIN"},  # the page's own origin
        {"Host": "localhost:PORT", "Origin": "http://localhost:PORT"},
        {"Origin": "http://allowed.example:9000"},  # --allow-origin
    ],
)
def test_the_own_page_and_allowed_origins_connect(running, headers):
    fill = {"ORIGIN": running.url, "PORT": str(running.port)}
    headers = {k: v.replace("ORIGIN", fill["ORIGIN"]).replace("PORT", fill["PORT"]) for k, v in headers.items()}
    status, kind = asyncio.run(_handshake(running.url, headers))
    assert (status, kind) == (101, "welcome")


def test_page_requests_check_host_and_carry_protective_headers(running):
    async def main():
        async with aiohttp.ClientSession() as http:
            async with http.get(running.url + "/") as r:
                assert r.status == 200
                page_headers = dict(r.headers)
            async with http.get(running.url + "/static/app.js", headers={"Host": "evil.example"}) as r:
                rebound = r.status, await r.text()
            async with http.get(running.url + "/static/nope.js") as r:
                missing = r.status, dict(r.headers)
        return page_headers, rebound, missing

    page_headers, rebound, missing = asyncio.run(main())
    for name, value in SECURITY_HEADERS.items():
        assert page_headers[name] == value
        assert missing[1][name] == value  # error pages carry them too
    assert "frame-ancestors 'none'" in page_headers["Content-Security-Policy"]
    assert rebound[0] == 403 and "evil.example" in rebound[1]
    assert missing[0] == 404


def test_origin_policy_rules():
    policy = OriginPolicy("192.168.0.7", ["https://lab.example"])
    assert policy.refusal("192.168.0.7:8765", "http://192.168.0.7:8765") is None
    assert policy.refusal("[::1]:8765", "http://[::1]:8765") is None
    assert policy.refusal("localhost", "http://localhost") is None  # port 80 is the default
    assert policy.refusal("localhost:8765", "https://lab.example") is None
    assert policy.refusal("localhost:8765", "http://localhost:8766") is not None
    assert policy.refusal("localhost:8765", "http://localhost.evil.example:8765") is not None
    assert policy.refusal(None, None) == "missing Host header"
    assert policy.refusal("localhost:99999", None) is not None
    # 0.0.0.0 is an address to bind, never a name a page is reached by.
    assert "0.0.0.0" not in OriginPolicy("0.0.0.0").host_names


def test_allow_origin_is_validated():
    assert normalise_origin("HTTP://Lab.Example:80/") == "http://lab.example"
    for bad in ("lab.example", "ftp://lab.example", "http://lab.example/page", "http://u:p@lab.example"):
        with pytest.raises(ValueError, match="--allow-origin"):
            normalise_origin(bad)
