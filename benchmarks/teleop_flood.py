"""Fair service of the live server under a flood: how many control steps a well-behaved session
gets while another connection floods its socket from another process.

    python benchmarks/teleop_flood.py [--seconds 4] [--frame x] [--out runs/bench_flood.json]

A :class:`TeleopServer` on a loopback port (kinematic tier); ``tests/flood_client.py`` floods one
socket with ``--frame`` (default the text ``x``; pass a joystick message to flood with valid
frames) while a second client drives its session for ``--seconds`` and counts its steps. Prints
the steps against the periods of the window, the missed deadlines, and what the server read from
the flood. Before the frame budget, the text flood left the session 78 steps of 272.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


async def _session(url: str, seconds: float) -> dict:
    import aiohttp

    async with aiohttp.ClientSession() as http, http.ws_connect(url + "/ws") as ws:
        first = last = None
        t0 = None
        await ws.send_str(json.dumps({"v": 1, "type": "joystick", "x": 0.5, "y": 0.0}))
        while t0 is None or time.monotonic() - t0 < seconds:
            msg = json.loads((await ws.receive()).data)
            if msg["type"] == "state":
                if first is None:
                    first, t0 = msg, time.monotonic()
                last = msg
        wall = time.monotonic() - t0
    return {
        "steps": last["step"] - first["step"],
        "periods": round(wall / 0.01),
        "missed_deadlines": last["missed_deadlines"] - first["missed_deadlines"],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="the session's window (default 4 s)")
    parser.add_argument("--frame", default="x", help="what the flood sends (default the text x)")
    parser.add_argument("--out", default=None, help="also write the record as JSON here")
    args = parser.parse_args(argv)

    from teleop_helpers import RunningServer

    import jaxmobman as jm
    from jaxmobman.apps.teleop.server import TeleopServer

    server = TeleopServer(jm.KinematicPlant(), record_dir="/tmp/jaxmobman-flood", max_sessions=2, log=lambda s: None)
    with RunningServer(server) as rs:
        flood_s = args.seconds + 2.0
        flood = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "flood_client.py"), rs.url + "/ws", str(flood_s), args.frame],
            stdout=subprocess.PIPE,
            text=True,
        )
        time.sleep(1.0)
        record = asyncio.run(_session(rs.url, args.seconds))
        flooded = json.loads(flood.communicate(timeout=120)[0])
        record.update(
            frame=args.frame,
            flood_sent=flooded["sent"],
            flood_read=server.admitted_frames - 1 + server.dropped_frames,
            flood_closed=flooded["closed"],
        )
    print(
        f"session: {record['steps']} steps of {record['periods']} periods, {record['missed_deadlines']} missed "
        f"deadlines; flood: {record['flood_sent']:,} frames sent, {record['flood_read']} read by the server, "
        f"closed with {record['flood_closed']}"
    )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
