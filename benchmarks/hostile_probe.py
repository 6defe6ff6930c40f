"""The hostile cases of the second hardening round, run against a source tree as a user would.

``python benchmarks/hostile_probe.py --tree DIR --out FILE.json`` runs each case through the
``jaxmobman`` command of the tree ``DIR`` (its package first on ``PYTHONPATH``), each in a
subprocess with a timeout, and records one outcome per case: the exit status, the last line of
its error output, whether it hung, its peak resident size, and what it left behind. Run it on
two trees (say, a checkout of an earlier commit and this one) to get the before/after table::

    git worktree add /tmp/before <commit>
    python benchmarks/hostile_probe.py --tree /tmp/before --out runs/hostile_before.json
    python benchmarks/hostile_probe.py --tree . --out runs/hostile_after.json
    python benchmarks/hostile_probe.py --table runs/hostile_before.json runs/hostile_after.json

Every connection goes to this machine's loopback addresses. The cases that would write into the
root folder are not run.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import pickle
import re
import socket
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

SMALL = ["--n", "4", "--horizon", "60", "--no-progress"]


def _run(tree: Path, args: list[str], cwd: Path, timeout: float = 120.0, stdin=None) -> dict:
    """``jaxmobman *args`` from ``tree``: exit status, last error line, peak resident MB, seconds."""
    code = (
        "import sys\n"
        "from jaxmobman.cli import main\n"
        "try:\n"
        "    status = main(sys.argv[1:])\n"
        "except SystemExit as e:\n"
        "    status = e.code\n"
        "except BaseException as e:\n"
        "    import traceback; traceback.print_exc(); status = 'traceback ' + type(e).__name__\n"
        "peak = [l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
        "print('PROBE', status, peak, file=sys.stderr)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(tree), JAXMOBMAN_HOST_DEVICES="1", JAXMOBMAN_COMPILE_CACHE="off")
    env.pop("XLA_FLAGS", None)
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    peak_mb = 0.0
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        try:
            status = Path(f"/proc/{proc.pid}/status").read_text()
            peak_mb = int(next(l.split()[1] for l in status.splitlines() if l.startswith("VmHWM"))) / 1024
        except (OSError, StopIteration):
            pass
        proc.kill()
        proc.communicate()
        return {"outcome": f"still running after {timeout:.0f} s (killed)", "peak_mb": round(peak_mb)}
    err = err.decode(errors="replace").strip().splitlines()
    probe = next((line for line in reversed(err) if line.startswith("PROBE ")), None)
    rest = [line for line in err if not line.startswith("PROBE ")]
    last = rest[-1] if rest else ""
    result = {"seconds": round(time.monotonic() - t0, 1), "last_line": last[:300]}
    if probe is None:
        result["outcome"] = "crashed"
    else:
        _, status, peak = probe.split(" ", 2)
        peak_mb = int(peak.split()[-1]) / 1024
        result["outcome"] = "traceback" if status.startswith("traceback") else f"exit {status}"
        result["peak_mb"] = round(peak_mb)
        if any(line.startswith("Traceback") for line in rest):
            result["outcome"] += " (traceback printed)"
    result["stdout_tail"] = out.decode(errors="replace").strip().splitlines()[-3:]
    return result


def _valid(n=4, t=60, k=3) -> dict:
    rng = np.random.default_rng(0)
    return {
        "joystick": rng.normal(scale=0.2, size=(n, t, 2)).astype(np.float32),
        "dt": np.asarray(0.01),
        "obstacles": rng.uniform(1.5, 3.0, size=(n, k, 2)).astype(np.float32),
        "obstacle_mask": np.ones((n, k), bool),
        "q0": np.tile(np.array([0.6, -1.2, 0, 0, 0, 0, 0], np.float32), (n, 1)),
    }


def _with_member(path: Path, name: str, raw: bytes) -> Path:
    np.savez(path, **{k: v for k, v in _valid().items() if k != name})
    with zipfile.ZipFile(path, "a") as z:
        z.writestr(name + ".npy", raw)
    return path


def _header(text: str) -> bytes:
    text = text.ljust(118) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode()


def _gains_text(tree: Path, **raw) -> str:
    code = "import json, jaxmobman as jm; print(json.dumps(jm.Gains().to_dict()))"
    data = json.loads(
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=tree,
            env=dict(os.environ, PYTHONPATH=str(tree)),
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    body = ", ".join(f'"{k}": {raw.pop(k) if k in raw else json.dumps(v)}' for k, v in data.items())
    return "{" + body + "".join(f', "{k}": {v}' for k, v in raw.items()) + "}"


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _chunks(folder: Path) -> list[Path]:
    return sorted((folder / "chunks").glob("chunk_*.npz"))


def _interrupted_sweep(tree: Path, work: Path, name: str) -> Path:
    """A sweep of 8 scenarios in chunks of 2 stopped after its second chunk (by a patched writer)."""
    out = work / name
    code = (
        "try:\n"  # the layered tree, or an earlier flat one
        "    import jaxmobman.eval.sweep as sw\n"
        "except ImportError:\n"
        "    import jaxmobman.sweep as sw\n"
        "from jaxmobman.cli import main\n"
        "calls = [0]\n"
        "real = sw.atomic_write\n"
        "def write(path, fn):\n"
        "    real(path, fn)\n"
        "    if path.name.startswith('chunk_'):\n"
        "        calls[0] += 1\n"
        "        if calls[0] == 2: raise KeyboardInterrupt\n"
        "sw.atomic_write = write\n"
        "try:\n"
        f"    main(['sweep', '--n', '8', '--horizon', '60', '--chunk-size', '2', '--no-progress',"
        f" '--out', {str(out)!r}])\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
    )
    env = dict(os.environ, PYTHONPATH=str(tree), JAXMOBMAN_HOST_DEVICES="1", JAXMOBMAN_COMPILE_CACHE="off")
    subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, timeout=300)
    return out


def _resume_args(out: Path) -> list[str]:
    return ["sweep", "--n", "8", "--horizon", "60", "--chunk-size", "2", "--no-progress", "--out", str(out), "--resume"]


def _success_rate(out: Path) -> float | None:
    try:
        return json.loads((out / "summary.json").read_text())["success_rate"]
    except (OSError, ValueError, KeyError):
        return None


def _teleop(tree: Path, args: list[str], work: Path):
    env = dict(os.environ, PYTHONPATH=str(tree), JAXMOBMAN_HOST_DEVICES="1", PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxmobman.cli", "teleop", "--record-dir", str(work / "rec"), *args],
        cwd=work,  # not the caller's folder: ``-m`` puts the working folder first on the path
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    lines, deadline = [], time.monotonic() + 120
    while time.monotonic() < deadline:
        line = proc.stdout.readline().decode()
        if not line:
            break
        lines.append(line.strip())
        if "teleop: open" in line:
            break
    time.sleep(1)  # an earlier version printed its URL before it listened
    return proc, lines


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _http(address: str, port: int, payload: bytes, timeout=5.0) -> bytes:
    with socket.create_connection((address, port), timeout=timeout) as s:
        s.sendall(payload)
        data = b""
        while True:
            try:
                part = s.recv(65536)
            except (ConnectionResetError, TimeoutError):
                break
            if not part:
                break
            data += part
    return data


def cases(tree: Path, work: Path) -> dict:
    results: dict[str, dict] = {}

    def case(name, fn):
        folder = work / f"case{len(results):02d}"
        folder.mkdir()
        try:
            results[name] = fn(folder)
        except Exception as exc:  # the probe itself failed on this tree: say so
            results[name] = {"outcome": f"probe error {type(exc).__name__}: {exc}"[:300]}
        print(f"{name}: {results[name].get('outcome')} | {results[name].get('last_line', '')[:120]}", flush=True)

    def crafted_pickle(d):
        marker = d / "ran_code"
        (d / "run").mkdir()
        (d / "run" / "checkpoint.pkl").write_bytes(pickle.dumps({"loop": _Evil(marker)}))
        r = _run(
            tree,
            [
                "tune",
                "--out",
                str(d / "run"),
                "--resume",
                "--iterations",
                "1",
                "--n-train",
                "2",
                "--n-val",
                "2",
                "--n-test",
                "2",
                "--batch-size",
                "2",
                "--horizon",
                "30",
                "--no-progress",
            ],
            d,
        )
        return {**r, "ran_code": marker.exists()}

    case("1 tune --resume on a crafted checkpoint.pkl", crafted_pickle)

    def negative_dim(d):
        path = d / "neg.npz"  # a joystick of (-1, 1000, 2) over 2,097,152,000 deflated zeros: 9 MB
        np.savez(path, dt=np.asarray(0.01), obstacles=np.ones((4, 3, 2), np.float32))
        with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
            with z.open("joystick.npy", "w", force_zip64=True) as f:
                f.write(_header("{'descr': '<f4', 'fortran_order': False, 'shape': (-1, 1000, 2), }"))
                for _ in range(125):
                    f.write(bytes(16_777_216))
        r = _run(tree, ["sweep", "--n", "4", "--scenarios", str(path), "--out", str(d / "out")], d)
        return {**r, "file_mb": round(path.stat().st_size / 1e6, 1)}

    case("2 sweep --n 4 on a 9 MB archive declaring (-1, 1000, 2)", negative_dim)
    case(
        "2 --gains /dev/zero",
        lambda d: _run(tree, ["sweep", *SMALL, "--gains", "/dev/zero", "--out", str(d / "o")], d, 15),
    )
    case(
        "2 --scenarios /dev/zero",
        lambda d: _run(tree, ["sweep", *SMALL, "--scenarios", "/dev/zero", "--out", str(d / "o")], d, 15),
    )

    def fifo(flag):
        def run(d):
            os.mkfifo(d / "fifo")
            return _run(tree, ["sweep", *SMALL, flag, str(d / "fifo"), "--out", str(d / "o")], d, 15)

        return run

    case("2 --scenarios on a FIFO", fifo("--scenarios"))
    case("2 --gains on a FIFO", fifo("--gains"))

    def slow_requests(d):
        import select

        port = _free_port()
        proc, _ = _teleop(tree, ["--port", str(port)], d)
        try:
            sockets = []
            for _ in range(300):
                s = socket.create_connection(("127.0.0.1", port), timeout=30)
                s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                sockets.append(s)
            time.sleep(30)
            readable, _, _ = select.select(sockets, [], [], 0)
            still_open = len(sockets) - len(readable)
            for s in sockets:
                s.close()
        finally:
            proc.terminate()
            proc.wait(30)
        return {"outcome": f"{still_open} of 300 half-sent requests still open after 30 s"}

    case("2 half-sent HTTP requests to the live server", slow_requests)

    def cut_header(flag):
        def run(d):
            text = b"{'descr': '<f4', 'fortran_order': False, 'shape': (4, 5"
            path = _with_member(
                d / "cut.npz", "joystick", b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text
            )
            args = (
                ["sweep", *SMALL, "--scenarios", str(path), "--out", str(d / "o")]
                if flag == "sweep"
                else ["teleop", "--scenario", str(path), "--record-dir", str(d / "rec"), "--port", str(_free_port())]
            )
            return _run(tree, args, d, 60)

        return run

    case("3 .npy header cut inside its dict (sweep --scenarios)", cut_header("sweep"))
    case("3 .npy header cut inside its dict (teleop --scenario)", cut_header("teleop"))

    def gains_file(**raw):
        def run(d):
            (d / "g.json").write_text(_gains_text(tree, **raw))
            return _run(tree, ["sweep", *SMALL, "--gains", str(d / "g.json"), "--out", str(d / "o")], d)

        return run

    case("3 a 4000-digit integer gain", gains_file(alpha_max="9" * 4000))

    def overflow(flag, value):
        def run(d):
            r = _run(tree, ["sweep", *SMALL, flag, value, "--out", str(d / "o")], d)
            return {**r, "left_chunks": (d / "o" / "chunks").exists()}

        return run

    case("3 --seed 99999999999999999999999", overflow("--seed", "9" * 23))
    case("3 --horizon 100000000000", overflow("--horizon", "100000000000"))

    def save_to_folder(d):
        (d / "here").mkdir()
        r = _run(tree, ["sweep", *SMALL, "--save-scenarios", str(d / "here"), "--out", str(d / "o")], d)
        return {**r, "results_written_first": (d / "o" / "summary.json").exists()}

    case("3 --save-scenarios naming a folder", save_to_folder)

    def lock_list(d):
        (d / "o").mkdir()
        (d / "o" / ".sweep.lock").write_text("[1, 2, 3]")
        return _run(tree, ["sweep", *SMALL, "--out", str(d / "o")], d)

    case("3 a .sweep.lock holding a JSON list", lock_list)

    def metrics_folder(d):
        (d / "o" / "metrics.npz").mkdir(parents=True)
        r = _run(tree, ["sweep", *SMALL, "--out", str(d / "o")], d)
        return {**r, "computed_first": (d / "o" / "chunks").exists() or r.get("seconds", 0) > 20}

    case("3 metrics.npz being a folder", metrics_folder)

    def bad_chunk(kind):
        def run(d):
            out = _interrupted_sweep(tree, d, "cut")
            chunks = _chunks(out)
            if not chunks:
                return {"outcome": "probe: no chunk written"}
            first = chunks[0]
            if kind == "truncated":
                first.write_bytes(first.read_bytes()[: first.stat().st_size // 2])
            else:  # every scenario's success flipped, still a valid archive
                with np.load(first) as data:
                    arrays = {k: data[k] for k in data.files}
                arrays["success"] = ~arrays["success"].astype(bool)
                buffer = io.BytesIO()
                np.savez(buffer, **arrays)
                first.write_bytes(buffer.getvalue())
            r = _run(tree, _resume_args(out), d)
            return {**r, "success_rate": _success_rate(out)}

        return run

    case("4 a truncated chunk, then --resume", bad_chunk("truncated"))
    case("4 a chunk edited to stay a valid zip, then --resume", bad_chunk("edited"))

    def empty_lock(d):
        (d / "o").mkdir()
        lock = d / "o" / ".sweep.lock"
        lock.write_bytes(b"")
        old = time.time() - 60
        os.utime(lock, (old, old))
        return _run(tree, ["sweep", *SMALL, "--out", str(d / "o")], d)

    case("4 an empty lock file a minute old", empty_lock)

    def junk_manifest(d):
        out = _interrupted_sweep(tree, d, "cut")
        (out / "chunks" / "manifest.json").write_text("junk")
        r = _run(tree, _resume_args(out), d)
        return {**r, "success_rate": _success_rate(out)}

    case("4 a junk chunks/manifest.json, then --resume", junk_manifest)

    def rerun(resume):
        def run(d):
            _run(tree, ["sweep", *SMALL, "--seed", "1", "--out", str(d / "o")], d)
            first = (d / "o" / "metrics.npz").read_bytes()
            r = _run(
                tree, ["sweep", *SMALL, "--seed", "2", "--out", str(d / "o"), *(["--resume"] if resume else [])], d
            )
            kept = any(p.read_bytes() == first for p in d.rglob("metrics.npz"))
            return {**r, "earlier_results_kept": kept}

        return run

    case("4 a plain rerun with another --seed into a finished folder", rerun(False))
    case("4 --resume with another --seed into a finished folder", rerun(True))

    def wildcard_host(d):
        port = _free_port()
        proc, lines = _teleop(tree, ["--host", "0.0.0.0", "--port", str(port)], d)
        try:
            printed = next((l for l in lines if "teleop: open" in l), "")
            url = printed.split("open ")[-1].split(" ")[0]
            token = url.split("?token=")[-1] if "?token=" in url else ""
            host_header = url.split("//")[-1].split("/")[0]
            # The printed URL's Host header, sent over loopback (0.0.0.0 is not connected to).
            reply = _http(
                "127.0.0.1",
                port,
                f"GET /?token={token} HTTP/1.1\r\nHost: {host_header}\r\nConnection: close\r\n\r\n".encode(),
            )
            own = _http(
                "127.0.0.2",
                port,
                f"GET /?token={token} HTTP/1.1\r\nHost: 127.0.0.2:{port}\r\nConnection: close\r\n\r\n".encode(),
            )
        finally:
            proc.terminate()
            proc.wait(30)

        def status(r):
            return r.split(b"\r\n")[0].decode()

        return {"outcome": f"printed {url[:60]}: {status(reply)}; Host 127.0.0.2 (an own address): {status(own)}"}

    case("5 teleop --host 0.0.0.0: the printed URL, and an own address", wildcard_host)

    def recordings_at_once(d):
        port = _free_port()
        proc, _ = _teleop(tree, ["--port", str(port), "--max-recordings", "2", "--max-sessions", "4"], d)
        try:
            import asyncio

            import aiohttp

            async def one(http):
                async with http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
                    while json.loads((await ws.receive(timeout=10)).data)["type"] != "welcome":
                        pass
                    await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "start"}))
                    while True:
                        msg = json.loads((await ws.receive(timeout=10)).data)
                        if msg["type"] in ("recording", "error"):
                            break
                    if msg["type"] == "recording":
                        await asyncio.sleep(0.2)
                        await ws.send_str(json.dumps({"v": 1, "type": "record", "action": "stop"}))
                        while json.loads((await ws.receive(timeout=10)).data)["type"] != "recorded":
                            pass
                    return msg["type"]

            async def main():
                async with aiohttp.ClientSession() as http:
                    return await asyncio.gather(*(one(http) for _ in range(4)))

            outcomes = asyncio.run(main())
        finally:
            proc.terminate()
            proc.wait(30)
        files = len(list((d / "rec").glob("*.npz")))
        return {"outcome": f"{outcomes.count('recording')} of 4 admitted, {files} files (limit 2)"}

    case("5 four recordings started at once, --max-recordings 2", recordings_at_once)

    def empty_out(d):
        r = _run(tree, ["sweep", *SMALL, "--out", ""], d)
        return {**r, "wrote_into_cwd": (d / "summary.json").exists()}

    case('6 --out ""', empty_out)

    def port_zero(d):
        proc, lines = _teleop(tree, ["--port", "0"], d)
        proc.terminate()
        proc.wait(30)
        return {"outcome": next((l for l in lines if "teleop: open" in l), "no URL printed")[:100]}

    case("6 teleop --port 0", port_zero)
    case("6 duplicate keys in a gains file", _dup(tree))
    case("6 a gains value null", gains_file(alpha_max="null"))
    case("6 a 5000-digit gain", gains_file(alpha_max="9" * 5000))

    def bad_request(d):
        port = _free_port()
        proc, _ = _teleop(tree, ["--port", str(port)], d)
        try:
            reply = _http("127.0.0.1", port, b"NOT A REQUEST\r\n\r\n").decode("latin1")
        finally:
            proc.terminate()
            proc.wait(30)
        head = reply.split("\r\n\r\n")[0]
        return {
            "outcome": f"{head.splitlines()[0] if head else 'no reply'}; protective headers: "
            f"{'Content-Security-Policy' in head}"
        }

    case("6 aiohttp's own 400 reply", bad_request)
    return results


def _dup(tree: Path):
    def run(d):
        text = _gains_text(tree)
        (d / "g.json").write_text(text[:-1] + ', "alpha_max": 3.0}')
        r = _run(tree, ["sweep", *SMALL, "--gains", str(d / "g.json"), "--out", str(d / "o")], d)
        return r

    return run


def table(before: dict, after: dict) -> str:
    def cell(r: dict) -> str:
        text = r.get("outcome", "")
        extra = [f"{k}={v}" for k, v in r.items() if k not in ("outcome", "last_line", "stdout_tail", "seconds")]
        if r.get("last_line") and "exit 0" not in text:
            text += ": " + r["last_line"].replace("|", "/")[:140]
        text = re.sub(r"/tmp/[^/ ]+/case\d+/", "", text)  # the probe's own scratch folders
        return (text + (" (" + ", ".join(extra) + ")" if extra else "")).replace("\n", " ")

    lines = ["| case | before | after |", "|---|---|---|"]
    for name in before:
        lines.append(f"| {name} | {cell(before[name])} | {cell(after.get(name, {}))} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, help="the source tree whose jaxmobman is probed")
    parser.add_argument("--out", type=Path, help="JSON record of the outcomes")
    parser.add_argument("--table", nargs=2, type=Path, metavar=("BEFORE", "AFTER"), help="print the markdown table")
    args = parser.parse_args(argv)
    if args.table:
        print(table(*(json.loads(p.read_text())["cases"] for p in args.table)))
        return 0
    if args.tree is None or args.out is None:
        parser.error("--tree and --out, or --table BEFORE AFTER")
    with tempfile.TemporaryDirectory() as work:
        results = cases(args.tree.resolve(), Path(work))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"tree": str(args.tree), "cases": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
