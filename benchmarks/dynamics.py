"""Throughput of the dynamics tiers, measured side by side: MJX, C MuJoCo, and open-loop ``mujoco.rollout``.

Run with ``python benchmarks/dynamics.py [--out FILE]`` (``make bench-dynamics``). In one process,
with the same model (:func:`jaxmobman.plants.mjcf.robot_mjcf`, 5 ms physics steps, 2 per 10 ms
control period) and N = 1024 random scenarios of T control steps:

1. **anchor**: ``mujoco.rollout`` alone with open-loop controls, on every core, as one call of
   ``2 T`` physics steps and as ``T`` calls of 2 (what a closed loop must do). The controls are
   those the closed loop itself sent (recorded from a C MuJoCo tier run), so the physics does the
   same work as in the tier (contacts, saturated servos, solver iterations); random constant
   controls, which make lighter work, are timed beside them;
2. the **C MuJoCo tier**: the sweep program (controller, ``MujocoPlant``, metrics) on one JAX device
   with the physics on every core;
3. the **MJX tier**: the sweep program with ``MJXPlant`` on every JAX device (512 scenarios per
   device and call at most), for several MJX settings: the defaults (solver 100 iterations,
   line search 50), fewer solver iterations, and sphere wheels (1 contact point each instead of
   the cylinder's 3 or 4); and, in a child process, the default settings without
   ``--xla_cpu_experimental_ynn_fusion_type=`` (set here, as ``jaxmobman sweep --tier mjx`` does).

Figures are control steps per second (physics steps are twice as many), best of ``--repeats``,
compile time apart (the first call). The record is printed and written as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

from jaxmobman.apps.bench.throughput import best_time  # noqa: E402

#: MJX settings measured (label -> MJXPlant keyword arguments).
MJX_VARIANTS = {
    "default": {},
    "iterations=4, ls_iterations=8": {"iterations": 4, "ls_iterations": 8},
    "iterations=1, ls_iterations=4": {"iterations": 1, "ls_iterations": 4},
    "sphere wheels": {"wheel": "sphere"},
}


def _scenarios(n: int, horizon: int):
    import jax

    import jaxmobman as jm
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

    return random_scenarios(jax.random.key(0), n, GeneratorConfig(horizon=horizon), jm.Robot())


def measure_anchor(n: int, horizon: int, substeps: int, repeats: int) -> dict:
    """Open-loop ``mujoco.rollout`` on every core, one long call and one call per control period,
    (a) with the controls the closed loop itself sent (the same physics workload: contacts,
    saturation and solver iterations as in the C MuJoCo tier) and (b) with random constant ones."""
    import jax
    import mujoco
    import numpy as np
    from mujoco import rollout

    import jaxmobman as jm
    from jaxmobman.eval.sim_to_sim import run_tier
    from jaxmobman.plants import MujocoPlant

    robot = jm.Robot()
    plant = MujocoPlant(robot)
    m = plant.mj_model
    size, p, _ = plant._state_layout
    threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    runner = rollout.Rollout(nthread=threads)
    data = [mujoco.MjData(m) for _ in range(threads)]
    scenarios = _scenarios(n, horizon)
    _, record, _ = run_tier("mujoco", scenarios, robot, chunk_size=n, plant=plant)
    u = np.asarray(record.u_cmd, np.float64)  # (N, T, 4) as the controller sent them
    r, b = float(robot.wheel_radius), float(robot.half_track)
    closed = np.stack([u[..., 0], u[..., 1], (u[..., 2] + b * u[..., 3]) / r, (u[..., 2] - b * u[..., 3]) / r], -1)
    initial = np.zeros((n, size))
    initial[:, p : p + m.nq] = np.asarray(jax.vmap(lambda q: plant.init(robot, q).qpos)(scenarios.q0), np.float64)
    random = np.random.default_rng(0).uniform(-1, 1, (n, 1, m.nu)) * np.array([0.5, 0.5, 5.0, 5.0])
    random = np.repeat(random, horizon, axis=1)
    steps = horizon * substeps
    runner.rollout(m, data, initial, closed[:, :1], nstep=substeps)  # warm-up
    out = {"threads": threads}
    for label, ctrl in (("closed_loop_controls", closed), ("random_controls", random)):
        long = np.repeat(ctrl, substeps, axis=1)  # (N, T * substeps, nu)
        one_call = best_time(lambda long=long: runner.rollout(m, data, initial, long, nstep=steps), repeats)

        def per_period(ctrl=ctrl):
            state = initial
            for t in range(horizon):
                states, _ = runner.rollout(
                    m, data, state, np.repeat(ctrl[:, t : t + 1], substeps, axis=1), nstep=substeps
                )
                state = states[:, -1]

        per_call = best_time(per_period, repeats)
        out[label] = {
            "one_call_control_steps_per_s": n * horizon / one_call,
            "per_period_control_steps_per_s": n * horizon / per_call,
        }
    # The anchor of the ratios: the same workload as the closed loop, in one call.
    out["one_call_control_steps_per_s"] = out["closed_loop_controls"]["one_call_control_steps_per_s"]
    out["per_period_control_steps_per_s"] = out["closed_loop_controls"]["per_period_control_steps_per_s"]
    return out


def measure_tier(tier: str, n: int, horizon: int, repeats: int, **settings) -> dict:
    """The sweep program of ``tier`` over N scenarios in one chunk: compile (first call) and best rate."""
    import jax
    import numpy as np

    import jaxmobman as jm
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.plants import make_plant
    from jaxmobman.sim.batching import chunk_runner, plant_chunking

    robot, gains = jm.Robot(), jm.Gains()
    scenarios = _scenarios(n, horizon)
    plant = make_plant(tier, robot, **settings)
    fn = sweep_function(plant, jm.PaperController(), scenarios.dt)
    chunk, devices = plant_chunking(plant, n)
    devices = jax.local_devices() if devices is None else devices
    run = chunk_runner(fn, chunk, devices)
    chunks = [scenarios[s : s + chunk] for s in range(0, n, chunk)]
    t0 = time.perf_counter()
    run(chunks[0], robot, gains)
    first = time.perf_counter() - t0
    results = []

    def all_chunks():
        results[:] = [run(c, robot, gains) for c in chunks]

    wall = best_time(all_chunks, repeats)
    steady_first = wall / len(chunks)
    metrics = {k: np.concatenate([getattr(r, k) for r in results]) for k in results[0]._fields}
    return {
        "control_steps_per_s": n * horizon / wall,
        "compile_s": max(0.0, first - steady_first),
        "devices": len(devices),
        "chunk": chunk,
        "success_rate": float(metrics["success"].mean()),
        "torque_saturation_fraction_mean": float(metrics["torque_saturation_fraction"].mean()),
        "_metrics": metrics,
    }


def _against(metrics: dict, reference: dict) -> dict:
    """How far a variant's per-scenario metrics are from the reference's (the C MuJoCo tier's)."""
    import numpy as np

    same = metrics["success"] == reference["success"]
    d_rmse = np.abs(metrics["tracking_rmse"] - reference["tracking_rmse"])
    return {
        "same_outcome_share": float(same.mean()),
        "tracking_rmse_abs_diff_median_m": float(np.median(d_rmse)),
        "min_clearance_abs_diff_median_m": float(
            np.median(np.abs(metrics["min_clearance"] - reference["min_clearance"]))
        ),
    }


def agreement(n: int = 32, horizon: int = 300) -> dict:
    """Largest end-effector difference between the MJX and the C MuJoCo tiers on the same scenarios."""
    import numpy as np

    import jaxmobman as jm
    from jaxmobman.sim.rollout import batch_rollout

    robot = jm.Robot()
    sc = _scenarios(n, horizon)
    out = {}
    for tier in ("mjx", "mujoco"):
        from jaxmobman.plants import make_plant

        out[tier] = np.asarray(batch_rollout(make_plant(tier, robot), jm.PaperController(), robot, jm.Gains(), sc).xi)
    dev = np.linalg.norm(out["mjx"] - out["mujoco"], axis=-1)
    return {
        "scenarios": n,
        "steps": horizon,
        "max_ee_diff_m": float(dev.max()),
        "median_ee_diff_m": float(np.median(dev)),
    }


def _child_no_flag(n: int, horizon: int, repeats: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAXMOBMAN_BENCH_CHILD"] = "1"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--n", str(n), "--horizon", str(horizon)]
    cmd += ["--repeats", str(repeats)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def run(
    n: int = 1024, horizon: int = 200, repeats: int = 2, variants: dict | None = None, no_flag: bool = True, log=print
) -> dict:
    import jax

    from jaxmobman.apps.bench.throughput import machine_info

    variants = MJX_VARIANTS if variants is None else variants
    substeps = 2
    log(f"dynamics bench: N = {n}, T = {horizon} control steps ({substeps} physics steps each)")
    anchor = measure_anchor(n, horizon, substeps, repeats)
    log(f"  anchor: {anchor['one_call_control_steps_per_s']:,.0f} control steps/s")
    c_tier = measure_tier("mujoco", n, horizon, repeats)
    log(f"  C MuJoCo tier: {c_tier['control_steps_per_s']:,.0f}")
    reference = c_tier.pop("_metrics")
    mjx = {}
    for label, settings in variants.items():
        result = measure_tier("mjx", n, horizon, repeats, **settings)
        against = _against(result.pop("_metrics"), reference)
        mjx[label] = {"settings": settings, **result, "vs_mujoco_tier": against}
        log(f"  MJX {label}: {mjx[label]['control_steps_per_s']:,.0f} (compile {mjx[label]['compile_s']:.0f} s)")
    record = {
        "benchmark": "dynamics",
        "n": n,
        "horizon": horizon,
        "substeps": substeps,
        "timestep_s": 0.005,
        "anchor": anchor,
        "mujoco_tier": c_tier,
        "mjx_tier": mjx,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "devices": jax.local_device_count(),
        "agreement": agreement(),
        "machine": machine_info(),
        "repeats": repeats,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if no_flag:
        record["mjx_default_without_ynn_flag"] = _child_no_flag(n, horizon, repeats)
    base = anchor["one_call_control_steps_per_s"]
    record["ratio_anchor_over_mujoco_tier"] = base / c_tier["control_steps_per_s"]
    record["ratio_mujoco_tier_over_mjx"] = {
        k: c_tier["control_steps_per_s"] / v["control_steps_per_s"] for k, v in mjx.items()
    }
    log(format_record(record))
    return record


def format_record(r: dict) -> str:
    base = r["anchor"]["one_call_control_steps_per_s"]
    rnd = r["anchor"]["random_controls"]
    rows = [
        ("mujoco.rollout, closed loop's controls, 1 call", base),
        ("mujoco.rollout, closed loop's controls, per period", r["anchor"]["per_period_control_steps_per_s"]),
        ("mujoco.rollout, random controls, 1 call", rnd["one_call_control_steps_per_s"]),
        ("C MuJoCo tier (closed loop)", r["mujoco_tier"]["control_steps_per_s"]),
    ]
    rows += [(f"MJX tier, {k}", v["control_steps_per_s"]) for k, v in r["mjx_tier"].items()]
    if "mjx_default_without_ynn_flag" in r:
        rows.append(("MJX tier, default, no ynn XLA flag", r["mjx_default_without_ynn_flag"]["control_steps_per_s"]))
    c = r["mujoco_tier"]["control_steps_per_s"]
    lines = [f"{'form':<52}{'control steps/s':>16}{'anchor /':>10}{'C tier /':>10}"]
    lines += [f"{name:<52}{v:>16,.0f}{base / v:>9.2f}x{c / v:>9.2f}x" for name, v in rows]
    lines.append(f"{'accuracy of each setting':<52}{'success':>10}{'same outcome as C':>19}{'|d rmse| med':>14}")
    lines.append(f"{'  C MuJoCo tier':<52}{r['mujoco_tier']['success_rate']:>10.3f}")
    for k, v in r["mjx_tier"].items():
        a = v["vs_mujoco_tier"]
        lines.append(
            f"{'  ' + k:<52}{v['success_rate']:>10.3f}{a['same_outcome_share']:>19.3f}"
            f"{1e3 * a['tracking_rmse_abs_diff_median_m']:>11.3f} mm"
        )
    lines.append(
        f"C tier within {r['ratio_anchor_over_mujoco_tier']:.2f}x of open-loop mujoco.rollout (goal 1.5x); "
        f"MJX default {r['ratio_mujoco_tier_over_mjx']['default']:.2f}x slower than the C tier (goal 5x)"
    )
    compiles = ", ".join(f"{k} {v['compile_s']:.0f} s" for k, v in r["mjx_tier"].items())
    lines.append(f"compile (not in the rates): C tier {r['mujoco_tier']['compile_s']:.1f} s; MJX {compiles}")
    a = r["agreement"]
    lines.append(
        f"MJX vs C MuJoCo tier, {a['scenarios']} x {a['steps']} steps: end-effector difference max "
        f"{1e3 * a['max_ee_diff_m']:.2f} mm, median {1e3 * a['median_ee_diff_m']:.3f} mm"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/bench_dynamics.json")
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, default MJX settings only (a smoke run)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    for name in ("n", "horizon", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} = {getattr(args, name)}: expected an integer >= 1")
    if args.child:  # default MJX settings under whatever XLA_FLAGS the parent gave
        result = measure_tier("mjx", args.n, args.horizon, args.repeats)
        result.pop("_metrics")
        print(json.dumps(result))
        return 0
    if args.quick:
        record = run(n=16, horizon=10, repeats=1, variants={"default": {}}, no_flag=False)
    else:
        record = run(n=args.n, horizon=args.horizon, repeats=args.repeats)
    from jaxmobman.runtime.files import write_json

    print(f"wrote {write_json(args.out, record)}")
    return 0


if __name__ == "__main__":
    from jaxmobman.runtime.devices import configure_host_devices, configure_xla_for_mjx

    if not os.environ.get("JAXMOBMAN_BENCH_CHILD"):
        configure_xla_for_mjx()
    configure_host_devices()
    sys.exit(main())
