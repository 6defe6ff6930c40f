"""A live server bound beyond loopback needs the token it prints at start-up (as Jupyter does)."""

import asyncio
import json

import aiohttp
import pytest
from teleop_helpers import RunningServer

import jaxmobman as jm
from jaxmobman.apps.cli import build_parser
from jaxmobman.apps.commands import teleop_token
from jaxmobman.apps.teleop.server import TOKEN_COOKIE, TeleopServer

TOKEN = "a-token-of-twenty-four-c"


@pytest.fixture(scope="module")
def guarded(tmp_path_factory):
    server = TeleopServer(
        jm.KinematicPlant(), record_dir=tmp_path_factory.mktemp("rec"), token=TOKEN, log=lambda s: None
    )
    with RunningServer(server) as rs:
        yield rs


def test_every_request_needs_the_token_and_the_page_hands_it_to_its_socket(guarded):
    async def main():
        results = {}
        async with aiohttp.ClientSession() as http:
            for label, path in (("bare", "/"), ("wrong", "/?token=" + "x" * 24), ("health", "/health")):
                async with http.get(guarded.url + path) as r:
                    results[label] = (r.status, await r.text())
            try:
                async with http.ws_connect(guarded.url + "/ws"):
                    results["socket without"] = 101
            except aiohttp.WSServerHandshakeError as exc:
                results["socket without"] = exc.status
        jar = aiohttp.CookieJar(unsafe=True)  # keep the cookie of a 127.0.0.1 server
        async with aiohttp.ClientSession(cookie_jar=jar) as http:
            async with http.get(guarded.url + "/?token=" + TOKEN) as r:
                results["page"] = (r.status, r.cookies.get(TOKEN_COOKIE))
            async with http.ws_connect(guarded.url + "/ws") as ws:  # the cookie, as the page's script does
                results["socket"] = json.loads((await ws.receive(timeout=10)).data)["type"]
            async with http.get(guarded.url + "/health") as r:
                results["health with cookie"] = json.loads(await r.text())
        return results

    r = asyncio.run(main())
    for label in ("bare", "wrong", "health"):
        assert r[label][0] == 403 and "needs its token" in r[label][1], label
    assert r["socket without"] == 403
    assert r["page"][0] == 200 and r["page"][1] is not None
    cookie = r["page"][1]
    assert cookie["httponly"] and cookie["samesite"] == "Strict"
    assert r["socket"] == "welcome"
    assert r["health with cookie"]["refused_token"] >= 4


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["teleop"], None),  # loopback: no token
        (["teleop", "--host", "0.0.0.0"], "fresh"),
        (["teleop", "--host", "0.0.0.0", "--no-token"], None),
        (["teleop", "--token", TOKEN], TOKEN),
    ],
)
def test_the_cli_makes_a_token_beyond_loopback(argv, expected):
    parser = build_parser()
    token = teleop_token(parser, parser.parse_args(argv))
    if expected == "fresh":
        assert isinstance(token, str) and len(token) >= 24
    else:
        assert token == expected


def test_short_or_conflicting_tokens_are_refused(capsys):
    parser = build_parser()
    for argv in (["teleop", "--token", "short"], ["teleop", "--token", TOKEN, "--no-token"]):
        with pytest.raises(SystemExit):
            teleop_token(parser, parser.parse_args(argv))
    assert "at least 16" in capsys.readouterr().err
    with pytest.raises(ValueError, match="at least 16"):
        TeleopServer(jm.KinematicPlant(), token="short")
