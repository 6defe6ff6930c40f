"""The default test suite's time on this machine, as a record (docs/records/suite/default.json).

    python benchmarks/suite_time.py --out docs/records/suite/default.json

Runs the README's test selection (``make test`` less its lint: every case but the slow ones and the
marked groups) with the workers ``make test`` uses, and records the wall time, the number of cases
and the ten slowest, stamped with the command, commit, machine and date."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SELECTION = "not slow and not (mjx or notebook or packaging or browser)"


def run(workers: int) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", SELECTION]
    cmd += ["-n", str(workers), "--dist", "loadfile", "--durations=10"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    out = done.stdout
    if done.returncode != 0:
        raise SystemExit(f"the suite failed (exit {done.returncode}):\n{out[-4000:]}")
    counts = re.search(r"(\d+) passed(?:, (\d+) deselected)?", out)
    slowest = [
        {"seconds": float(m.group(1)), "phase": m.group(2), "test": m.group(3)}
        for m in re.finditer(r"^([\d.]+)s (setup|call|teardown)\s+(\S+)$", out, re.M)
    ]
    return {
        "selection": SELECTION,
        "workers": workers,
        "wall_s": round(wall, 1),
        "passed": int(counts.group(1)),
        "slowest": slowest,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/suite_time.json")
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)) + 1)
    args = parser.parse_args(argv)
    from jaxmobman.runtime.provenance import write_record

    data = run(args.workers)
    write_record(args.out, data, "python benchmarks/suite_time.py", argv)
    print(f"{data['passed']} passed in {data['wall_s']:.0f} s; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
