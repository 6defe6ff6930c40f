"""Throughput of the batched rollout against NumPy and a Python loop, measured side by side.

Run with ``jaxmobman bench [--out FILE]`` (or ``python benchmarks/throughput.py``). In one process:

1. jaxmobman's sweep path (rollout of the full controller and kinematic plant, then the metrics) at
   N = 4096, T = 2000, float32, in the chunks a sweep takes (1024 there) over every JAX device, and again on one
   device; compilation is timed apart (``jit(...).lower(...).compile()``);
2. the same controller in vectorised NumPy (``numpy_controller.py``), scalar-unrolled and in the
   plain per-scenario matrix form, at the same N;
3. a per-step Python loop over one scenario (the matrix form with N = 1);
4. the peak resident memory of ``jaxmobman sweep --n 16384 --horizon 6000`` with the default
   chunking, in a child process, cold (compiling) and warm (the sweep itself).

Each figure is the best of ``--repeats`` runs (these machines are noisy: compare the ratios, which
are measured in the same process minutes apart). The record is printed and written as JSON.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: The testbed's controllers timed beside the paper's (on every device only).
TESTBED = ("qp", "paper-qp")


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def machine_info() -> dict:
    import jax

    from jaxmobman.runtime.provenance import cpu_model

    return {
        "cpu": cpu_model(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": jax.device_count(),
        "numpy": np.__version__,
    }


def measure_jax(n: int, horizon: int, chunk: int, repeats: int, controller=None, one_device: bool = True) -> dict:
    """Sweep-path throughput of ``controller`` (default ``PaperController()``) over all local devices
    and (with ``one_device``) over one device, compile time apart."""
    import jax

    import jaxmobman as jm
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.sim.batching import round_chunk, vmap_chunk
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

    robot, gains = jm.Robot(), jm.Gains()
    config = GeneratorConfig(horizon=horizon)
    size = round_chunk(chunk)
    # The very program a sweep runs: robot and gains are traced arguments, shared by the batch.
    controller = jm.PaperController() if controller is None else controller
    fn = vmap_chunk(sweep_function(jm.KinematicPlant(), controller, config.dt), 2)
    key = jax.random.key(0)
    chunks = [random_scenarios(key, size, config, robot, start=s) for s in range(0, n, size)]
    jax.block_until_ready(chunks)
    devices = jax.local_devices()
    result = {}
    setups = (("all_devices", devices), ("one_device", devices[:1]))
    for label, used in setups if one_device else setups[:1]:
        per = size // len(used)
        t0 = time.perf_counter()
        shared = [jax.device_put((robot, gains), d) for d in used]
        compiled = [fn.lower(jax.device_put(chunks[0][:per], d), *shared[i]).compile() for i, d in enumerate(used)]
        compile_s = time.perf_counter() - t0
        placed = [[jax.device_put(c[i * per : (i + 1) * per], d) for i, d in enumerate(used)] for c in chunks]
        jax.block_until_ready([compiled[i](x, *shared[i]) for i, x in enumerate(placed[0])])  # warm-up

        def run(compiled=compiled, placed=placed, shared=shared):
            # Chunk after chunk as the sweep does; the devices of one chunk run concurrently.
            for parts in placed:
                jax.block_until_ready([compiled[i](x, *shared[i]) for i, x in enumerate(parts)])

        wall = best_time(run, repeats)
        result[label] = {"env_steps_per_s": len(chunks) * size * horizon / wall, "compile_s": compile_s}
    result["devices"] = len(devices)
    result["chunk_size"] = size
    return result


def _numpy_inputs(n: int, horizon: int):
    import jax

    import jaxmobman as jm
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

    sc = random_scenarios(jax.random.key(0), n, GeneratorConfig(horizon=horizon), jm.Robot())
    arrays = [np.asarray(x) for x in (sc.joystick, sc.obstacles, sc.obstacle_mask, sc.q0)]
    arrays[0], arrays[1], arrays[3] = (a.astype(np.float32) for a in (arrays[0], arrays[1], arrays[3]))
    return arrays, sc.dt


def measure_numpy(n: int, horizon: int, loop_steps: int, repeats: int) -> dict:
    import jaxmobman as jm
    from jaxmobman.apps.bench import numpy_controller as nc

    ctrl = jm.PaperController.original()
    params = nc.Params.from_jaxmobman(jm.Robot(), jm.Gains(), jm.KinematicPlant(), ctrl, np.float32)
    (joy, obs, mask, q0), dt = _numpy_inputs(n, horizon)
    unrolled = best_time(lambda: nc.rollout_unrolled(params, joy, obs, mask, q0, dt), repeats)
    matrix = best_time(lambda: nc.rollout_matrix(params, joy, obs, mask, q0, dt), repeats)
    one = (joy[:1, :loop_steps], obs[:1], mask[:1], q0[:1])
    loop = best_time(lambda: nc.rollout_matrix(params, *one, dt), repeats)
    return {
        "numpy_env_steps_per_s": n * horizon / unrolled,
        "numpy_matrix_env_steps_per_s": n * horizon / matrix,
        "python_loop_env_steps_per_s": loop_steps / loop,
    }


def agreement(n: int, horizon: int) -> dict:
    """Largest ``|q_JAX - q_NumPy|`` over a short float32 run (the float64 check is in the tests)."""
    import jax

    import jaxmobman as jm
    from jaxmobman.apps.bench import numpy_controller as nc
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

    robot, gains, plant, ctrl = jm.Robot(), jm.Gains(), jm.KinematicPlant(), jm.PaperController.original()
    sc = random_scenarios(jax.random.key(0), n, GeneratorConfig(horizon=horizon), robot)
    traj = jm.batch_rollout(plant, ctrl, robot, gains, sc)
    params = nc.Params.from_jaxmobman(robot, gains, plant, ctrl, np.float32)
    (joy, obs, mask, q0), dt = _numpy_inputs(n, horizon)
    q_np, _ = nc.rollout_unrolled(params, joy, obs, mask, q0, dt, record=True)
    dev = np.abs(q_np - np.asarray(traj.q)).max(axis=(1, 2))
    return {
        "scenarios": n,
        "steps": horizon,
        "max_abs_q_diff": float(dev.max()),
        "median_abs_q_diff": float(np.median(dev)),
    }


#: The memory sweep's child: the command, then its own peak resident set (``VmHWM``, kB) on its last
#: line of stderr. A child's ``ru_maxrss`` would not do: Linux carries into it the RSS of the process
#: it was forked from (this benchmark's, over 1 GB by then).
_MEMORY_CHILD = (
    "import sys\n"
    "from jaxmobman.cli import main\n"
    "code = main(sys.argv[1:])\n"
    "peak = [line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM')]\n"
    "sys.stderr.write(f'\\nVmHWM {peak[0] if peak else -1}\\n')\n"
    "sys.exit(code)\n"
)


def measure_memory(n: int, horizon: int) -> dict:
    """Peak RSS of a default-chunked sweep in a child process, twice on a fresh compilation cache:
    cold (the peak is XLA compiling the program) and warm (the peak of the sweep itself)."""
    peaks, walls = [], []
    with tempfile.TemporaryDirectory() as tmp:
        args = ["sweep", "--n", str(n), "--horizon", str(horizon), "--out", str(Path(tmp) / "out")]
        args += ["--no-progress", "--compile-cache", str(Path(tmp) / "cache")]
        for _ in range(2):
            t0 = time.perf_counter()
            child = subprocess.run(
                [sys.executable, "-c", _MEMORY_CHILD, *args],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            if child.returncode:
                raise RuntimeError(f"memory sweep failed ({child.returncode}): {child.stderr[-2000:]}")
            walls.append(time.perf_counter() - t0)
            kb = float(child.stderr.strip().splitlines()[-1].split()[1])
            peaks.append(kb / 1024 if kb >= 0 else float("nan"))
    return {
        "peak_rss_mb": peaks[1],
        "peak_rss_mb_cold": peaks[0],
        "memory_sweep": {"n": n, "horizon": horizon, "wall_s": walls[1], "wall_s_cold": walls[0]},
    }


def run(
    n: int = 4096,
    horizon: int = 2000,
    chunk: int | None = None,
    numpy_horizon: int = 400,
    loop_steps: int = 300,
    memory_n: int = 16384,
    memory_horizon: int = 6000,
    repeats: int = 3,
    log=print,
    quick: bool = False,
    command_line: str | None = None,
) -> dict:
    """The throughput record (``command_line``: what it is stamped as having been made by)."""
    import jaxmobman as jm
    from jaxmobman.runtime.provenance import stamp
    from jaxmobman.sim.batching import default_chunk_size

    chunk = default_chunk_size(n) if chunk is None else chunk  # the chunk a sweep takes
    log(f"jaxmobman bench: N = {n}, T = {horizon}, float32, chunks of {chunk}")

    jax_result = measure_jax(n, horizon, chunk, repeats, one_device=not quick)
    log(f"  JAX done ({jax_result['devices']} devices)")
    # The NumPy baselines are the 2006 form's arithmetic: time JAX on that form too, side by side.
    jax_2006 = measure_jax(n, horizon, chunk, repeats, jm.PaperController.original(), one_device=not quick)
    log("  JAX, 2006 form, done")
    others = {}
    for name in TESTBED:
        others[name] = measure_jax(n, horizon, chunk, repeats, jm.make_controller(name), one_device=False)
        log(f"  JAX, {name}, done")
    np_result = measure_numpy(n, numpy_horizon, loop_steps, max(1, repeats - 1))
    log("  NumPy done")
    check = agreement(64, 300)
    mem = measure_memory(memory_n, memory_horizon) if memory_n else {"peak_rss_mb": None}
    log("  memory done")
    fast = jax_result["all_devices"]["env_steps_per_s"]
    same = jax_2006["all_devices"]["env_steps_per_s"]
    record = stamp(
        {
            "benchmark": "throughput",
            "n": n,
            "horizon": horizon,
            "dtype": "float32",
            "env_steps_per_s": fast,
            "env_steps_per_s_one_device": jax_result.get("one_device", {}).get("env_steps_per_s"),
            "compile_s": jax_result["all_devices"]["compile_s"],
            "compile_s_one_device": jax_result.get("one_device", {}).get("compile_s"),
            "devices": jax_result["devices"],
            "chunk_size": jax_result["chunk_size"],
            **np_result,
            "numpy_horizon": numpy_horizon,
            "controllers": {
                "paper": {
                    **jax_result["all_devices"],
                    "one_device": jax_result.get("one_device"),
                    "ratio_vs_paper": 1.0,
                },
                "paper-2006": {
                    **jax_2006["all_devices"],
                    "one_device": jax_2006.get("one_device"),
                    "ratio_vs_paper": same / fast,
                },
                **{
                    name: {**r["all_devices"], "ratio_vs_paper": r["all_devices"]["env_steps_per_s"] / fast}
                    for name, r in others.items()
                },
            },
            "ratio_default_vs_2006": fast / same,
            "ratio_vs_numpy": same / np_result["numpy_env_steps_per_s"],
            "ratio_vs_numpy_matrix": same / np_result["numpy_matrix_env_steps_per_s"],
            "ratio_vs_python_loop": same / np_result["python_loop_env_steps_per_s"],
            "ratio_devices": fast / jax_result["one_device"]["env_steps_per_s"] if "one_device" in jax_result else None,
            "numpy_agreement_float32": check,
            **mem,
            "machine": machine_info(),
            "repeats": repeats,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        },
        command_line,
    )
    log(format_record(record))
    return record


def format_record(r: dict) -> str:
    same = r["controllers"]["paper-2006"]["env_steps_per_s"]
    one = r["env_steps_per_s_one_device"]  # None in a --quick run
    rows = [
        ("jaxmobman (default), all devices", r["env_steps_per_s"], r["env_steps_per_s"] / same),
        *([("jaxmobman (default), one device", one, one / same)] if one else []),
        ("jaxmobman 2006 form, all devices", same, 1.0),
        ("NumPy scalar-unrolled (2006)", r["numpy_env_steps_per_s"], 1 / r["ratio_vs_numpy"]),
        ("NumPy matrix form (2006)", r["numpy_matrix_env_steps_per_s"], 1 / r["ratio_vs_numpy_matrix"]),
        ("Python loop, one scenario", r["python_loop_env_steps_per_s"], 1 / r["ratio_vs_python_loop"]),
    ]
    lines = [f"{'form':<34}{'control steps/s':>18}{'vs 2006 JAX':>14}"]
    lines += [f"{name:<34}{value:>18,.0f}{ratio:>13.3g}x" for name, value, ratio in rows]
    lines.append(
        f"jaxmobman 2006 form / NumPy unrolled = {r['ratio_vs_numpy']:.1f}x, / NumPy matrix = "
        f"{r['ratio_vs_numpy_matrix']:.1f}x, / Python loop = {r['ratio_vs_python_loop']:.0f}x (same arithmetic); "
        f"default / 2006 form = {r['ratio_default_vs_2006']:.2f}x"
        + (f"; {r['devices']} devices = {r['ratio_devices']:.2f}x one" if r["ratio_devices"] else "")
    )
    lines.append(
        f"{'controller (sweep program, every device)':<42}{'control steps/s':>16}{'vs paper':>10}{'compile':>9}"
    )
    for name, c in r["controllers"].items():
        lines.append(f"{name:<42}{c['env_steps_per_s']:>16,.0f}{c['ratio_vs_paper']:>9.2f}x{c['compile_s']:>8.1f}s")
    on_one = f" ({r['compile_s_one_device']:.2f} s on one device)" if r["compile_s_one_device"] else ""
    lines.append(f"compile {r['compile_s']:.2f} s{on_one}, not in the rates")
    a = r["numpy_agreement_float32"]
    lines.append(f"NumPy vs JAX, float32, {a['scenarios']} x {a['steps']} steps: max |dq| = {a['max_abs_q_diff']:.2e}")
    if r.get("peak_rss_mb") is not None:
        m = r["memory_sweep"]
        lines.append(
            f"peak RSS of a sweep N = {m['n']}, T = {m['horizon']}: {r['peak_rss_mb']:.0f} MB warm "
            f"({m['wall_s']:.0f} s), {r['peak_rss_mb_cold']:.0f} MB compiling it ({m['wall_s_cold']:.0f} s)"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="jaxmobman bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/bench.json", help="JSON record (default runs/bench.json)")
    parser.add_argument("--n", type=int, default=4096)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no memory sweep (a smoke run)")
    args = parser.parse_args(argv)
    import shlex

    line = shlex.join(["jaxmobman", "bench", *(sys.argv[1:] if argv is None else argv)])
    for name in ("n", "horizon", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} = {getattr(args, name)}: expected an integer >= 1")
    if args.quick:
        record = run(
            n=64,
            horizon=50,
            chunk=32,
            numpy_horizon=20,
            loop_steps=20,
            memory_n=0,
            repeats=1,
            quick=True,
            command_line=line,
        )
    else:
        record = run(n=args.n, horizon=args.horizon, repeats=args.repeats, command_line=line)
    from jaxmobman.runtime.files import write_json

    out = Path(args.out)
    write_json(out, record)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from jaxmobman.runtime.devices import configure_host_devices

    configure_host_devices()
    sys.exit(main())
