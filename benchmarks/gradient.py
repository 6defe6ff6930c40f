"""Cost of a gradient of the tuning loss against a forward rollout, and its memory with and without
checkpointing (``python benchmarks/gradient.py [--n 1024 --horizon 2000 --out FILE]``).

Measured in one process, float32, on one device (the train step is one program): the jitted
forward loss over N scenarios, ``jax.value_and_grad`` of it through the checkpointed scan (what
``jaxmobman tune`` uses; and without its cotangent fences, ``Problem.fence_cotangents``), through
the plain scan, and in forward mode (one tangent per tuned
number, what ``jaxmobman tune --tier mjx`` uses; ``--tier mjx`` here measures that one and MJX's
forward pass). Memory is XLA's own account of each compiled program (``memory_analysis()``:
temporaries plus arguments and outputs); compile time apart. Beside each, what XLA's fusion
recomputes: the elementwise operations a control step executes (the forward and the reverse
scan) against the distinct ones before the fusion pass (``profile_sweep.recomputation``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def _mb(compiled) -> float | None:
    stats = compiled.memory_analysis()
    if stats is None:
        return None
    total = stats.temp_size_in_bytes + stats.argument_size_in_bytes + stats.output_size_in_bytes
    return total / 2**20


def tuning_problem(n: int, horizon: int, tier: str = "kinematic"):
    """``(robot, gains, theta, scenarios, problem)``: what this benchmark differentiates, the tuning
    loss of W, K, alpha_max at the default gains over ``n`` random scenarios of ``horizon`` steps."""
    import jax

    import jaxmobman as jm
    from jaxmobman.plants import make_plant
    from jaxmobman.sim.scenario import GeneratorConfig
    from jaxmobman.tune import params as tune_params
    from jaxmobman.tune import problem as tune_problem

    robot, base = jm.Robot(), jm.Gains()
    batch = jm.random_scenarios(jax.random.key(0), n, GeneratorConfig(horizon=horizon), robot)
    theta = tune_params.gains_to_theta(base, tune_params.DEFAULT_PARAMETERS)
    return robot, base, theta, batch, tune_problem.Problem(plant=make_plant(tier, robot))


def run(
    n: int = 1024, horizon: int = 2000, repeats: int = 2, log=print, tier: str = "kinematic", dump: str | None = None
) -> dict:
    """The record; ``dump``: XLA's dump folder of the fusion pass, as in ``profile_sweep.run``."""
    import dataclasses

    import jax

    from benchmarks.profile_sweep import before_fusion, recomputation
    from jaxmobman.plants import make_plant
    from jaxmobman.tune import problem as tune_problem

    robot, base, theta, batch, problem = tuning_problem(n, horizon, tier)
    plain = dataclasses.replace(problem, checkpoint=False)
    programs = {"forward": lambda th, sc: tune_problem.batch_loss(plain, robot, base, th, sc)}
    if tier == "kinematic":  # reverse mode (MJX's solver loop has none)
        unfenced = dataclasses.replace(problem, fence_cotangents=False)
        for name, p in (
            ("gradient_checkpointed", problem),
            ("gradient_checkpointed_unfenced", unfenced),
            ("gradient_plain", plain),
        ):
            programs[name] = jax.value_and_grad(lambda th, sc, p=p: tune_problem.batch_loss(p, robot, base, th, sc))
    # Forward mode: one tangent per tuned number, batched; no tape, so no checkpoint needed.
    programs["gradient_forward_mode"] = lambda th, sc: tune_problem.forward_value_and_grad(
        lambda t: tune_problem.batch_loss(plain, robot, base, t, sc), th
    )
    record = {"benchmark": "gradient", "tier": tier, "n": n, "horizon": horizon, "dtype": "float32"}
    for name, fn in programs.items():
        t0 = time.perf_counter()
        compiled = jax.jit(_named(fn, name)).lower(theta, batch).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(theta, batch))
        best = min(_time(lambda c=compiled: jax.block_until_ready(c(theta, batch))) for _ in range(repeats))
        record[name] = {"s": best, "compile_s": compile_s, "memory_mb": _mb(compiled)}
        log(f"  {name}: {best:.2f} s (compile {compile_s:.1f} s), XLA memory {record[name]['memory_mb']:.0f} MB")
        before = None if dump is None else before_fusion(dump, compiled.as_text())
        if before is not None:  # what XLA's fusion recomputes, per control step (forward and reverse scans)
            ops = recomputation(before, compiled.as_text(), make_plant(tier, robot).substeps, n, every_loop=True)
            record[name]["ops_per_step_executed"] = ops["ops_per_step_executed"]
            record[name]["ops_per_step_distinct"] = ops["ops_per_step_distinct"]
            log(
                f"    elementwise operations per control step: {ops['ops_per_step_executed']:.0f} executed, "
                f"{ops['ops_per_step_distinct']:.0f} distinct before fusion"
            )
    f = record["forward"]["s"]
    record["ratio_forward_mode_gradient_vs_forward"] = record["gradient_forward_mode"]["s"] / f
    if tier != "kinematic":
        log(f"gradient / forward = {record['ratio_forward_mode_gradient_vs_forward']:.2f}x (forward mode)")
        return record
    record["ratio_gradient_vs_forward"] = record["gradient_checkpointed"]["s"] / f
    record["ratio_unfenced_gradient_vs_forward"] = record["gradient_checkpointed_unfenced"]["s"] / f
    record["ratio_plain_gradient_vs_forward"] = record["gradient_plain"]["s"] / f
    record["memory_ratio_plain_vs_checkpointed"] = (
        record["gradient_plain"]["memory_mb"] / record["gradient_checkpointed"]["memory_mb"]
    )
    log(
        f"gradient / forward = {record['ratio_gradient_vs_forward']:.2f}x checkpointed "
        f"({record['ratio_unfenced_gradient_vs_forward']:.2f}x without the cotangent fences), "
        f"{record['ratio_plain_gradient_vs_forward']:.2f}x plain, "
        f"{record['ratio_forward_mode_gradient_vs_forward']:.2f}x forward mode; memory plain / checkpointed = "
        f"{record['memory_ratio_plain_vs_checkpointed']:.1f}x"
    )
    return record


def _named(fn, name: str):
    """``fn`` under ``name``, the name of its compiled module (found so in XLA's dump)."""

    def named(*args):
        return fn(*args)

    named.__name__ = named.__qualname__ = name
    return named


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks/gradient.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default="runs/bench_gradient.json")
    parser.add_argument(
        "--tier", choices=("kinematic", "mjx"), default="kinematic", help="mjx: forward mode only (default kinematic)"
    )
    args = parser.parse_args(argv)
    if args.tier == "mjx":
        from jaxmobman.runtime.devices import configure_xla_for_mjx

        configure_xla_for_mjx()
    for name in ("n", "horizon", "repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} = {getattr(args, name)}: expected an integer >= 1")
    print(f"gradient benchmark: {args.tier} tier, N = {args.n}, T = {args.horizon}, float32, one device")
    from benchmarks.profile_sweep import fusion_dump

    with fusion_dump() as dump:
        record = run(args.n, args.horizon, args.repeats, tier=args.tier, dump=dump)
    from benchmarks import write_record

    return write_record(args.out, record)


if __name__ == "__main__":
    sys.exit(main())
