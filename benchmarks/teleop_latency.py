"""Latency of the live teleoperation loop: one robot's controller-plus-plant step, and the control
period the server achieves with a client connected.

    python benchmarks/teleop_latency.py [--tier kinematic] [--seconds 10] [--out runs/bench_teleop.json]

In one process:

1. **step latency**: :meth:`LiveSession.step` (the jitted closed-loop step and the copy of its
   result to the host) called back to back ``--steps`` times with a moving joystick, after a
   warm-up; p50, p99 and max, against the 1 ms budget (100 Hz control with room to spare);
2. **live loop**: a :class:`TeleopServer` on a loopback port with a WebSocket client that drives
   the joystick at 50 Hz for ``--seconds``; the achieved period (mean and p99 of the intervals
   between step starts), the missed deadlines, and the simulated time against the wall clock.
   ``--load N`` runs N busy processes beside it (a loaded machine: this one has 2 cores).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def _plant(tier: str):
    import jaxmobman as jm
    from jaxmobman.plants import make_plant

    return make_plant(tier, jm.Robot())


def step_latency(tier: str, steps: int) -> dict:
    import numpy as np

    from jaxmobman.apps.teleop.session import LiveSession

    session = LiveSession(_plant(tier))
    compile_s = session.warm_up()
    for _ in range(100):  # warm caches
        session.step()
    times = []
    for i in range(steps):
        session.set_joystick(0.8 * math.cos(i / 150), 0.5 * math.sin(i / 90))
        t0 = time.perf_counter()
        session.step()
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {
        "steps": steps,
        "compile_s": compile_s,
        "p50_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }


def live_loop(tier: str, seconds: float, load: int) -> dict:
    import socket

    import aiohttp
    import numpy as np
    from aiohttp import web

    from jaxmobman.apps.teleop.server import TeleopServer

    server = TeleopServer(_plant(tier), tier=tier, record_dir="/tmp/jaxmobman-bench-teleop", log=lambda s: None)
    server.warm_up()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]

    async def main():
        runner = web.AppRunner(server.app())
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", port).start()
        states = []
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
                await ws.receive()  # welcome
                t0 = time.monotonic()
                next_send = t0
                while time.monotonic() - t0 < seconds:
                    now = time.monotonic()
                    if now >= next_send:
                        k = now - t0
                        await ws.send_str(
                            json.dumps({"v": 1, "type": "joystick", "x": 0.8 * math.cos(k), "y": 0.5 * math.sin(k)})
                        )
                        next_send += 0.02
                    try:
                        msg = await ws.receive(timeout=0.005)
                    except TimeoutError:
                        continue
                    if msg.type == aiohttp.WSMsgType.TEXT:
                        data = json.loads(msg.data)
                        if data["type"] == "state":
                            states.append((time.monotonic() - t0, data))
        finally:
            await runner.cleanup()
        return states

    try:
        states = asyncio.run(main())
    finally:
        for b in burners:
            b.kill()
            b.wait()
    wall = np.array([w for w, _ in states])
    sim = np.array([s["t"] for _, s in states])
    last = states[-1][1]
    rate = np.polyfit(wall, sim, 1)[0]  # simulated seconds per wall second
    return {
        "seconds": seconds,
        "load_processes": load,
        "states_received": len(states),
        "state_hz": len(states) / (wall[-1] - wall[0]),
        "steps": last["step"],
        "missed_deadlines": last["missed_deadlines"],
        "missed_share": last["missed_deadlines"] / max(1, last["step"]),
        "period_mean_ms": 1e3 * last["period_s"],
        "sim_time_per_wall_second": float(rate),
        "step_p99_ms_in_loop": 1e3 * last["step_p99_s"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tier", default="kinematic", choices=["kinematic", "mjx", "mujoco"])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--load", type=int, default=2, help="busy processes beside the loaded live-loop run")
    parser.add_argument("--out", default="runs/bench_teleop.json")
    args = parser.parse_args(argv)
    if args.steps < 10 or args.seconds <= 0 or args.load < 0:
        parser.error("--steps >= 10, --seconds > 0, --load >= 0 expected")
    from jaxmobman.apps.bench.throughput import machine_info
    from jaxmobman.runtime.files import write_json

    record = {
        "benchmark": "teleop_latency",
        "tier": args.tier,
        "step": step_latency(args.tier, args.steps),
        "live_loop": live_loop(args.tier, args.seconds, 0),
        "live_loop_loaded": live_loop(args.tier, args.seconds, args.load) if args.load else None,
        "machine": machine_info(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    s = record["step"]
    print(
        f"step latency ({args.tier}, {s['steps']} steps): p50 {s['p50_ms']:.3f} ms, p99 {s['p99_ms']:.3f} ms, "
        f"max {s['max_ms']:.2f} ms (budget 1 ms: p99 {'within' if s['p99_ms'] < 1 else 'OVER'})"
    )
    for key in ("live_loop", "live_loop_loaded"):
        r = record[key]
        if r is None:
            continue
        print(
            f"live loop, {r['load_processes']} busy processes: {r['steps']} steps in {r['seconds']:.0f} s, "
            f"mean period {r['period_mean_ms']:.3f} ms, missed deadlines {r['missed_deadlines']} "
            f"({100 * r['missed_share']:.2f} %), simulated/wall time {r['sim_time_per_wall_second']:.4f}, "
            f"states at {r['state_hz']:.0f} Hz"
        )
    print(f"wrote {write_json(args.out, record)}")
    return 0


if __name__ == "__main__":
    from jaxmobman.runtime.devices import configure_host_devices

    configure_host_devices(1)
    sys.exit(main())
