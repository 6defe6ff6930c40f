"""Where the tuning gradient's reverse pass spends its time: the gradient with its cotangents cut
at one part of the control step, timed against the full gradient
(``python benchmarks/gradient_cuts.py [--n 1024 --horizon 300 --repeats 5 --cuts A,B --out FILE]``).

A cut puts ``jax.lax.stop_gradient`` on one part's outputs while the gradient program is traced,
so the transpose of that part, and of whatever only it feeds, is gone. The cut gradient is wrong;
its speed-up over the full one bounds what that part's reverse pass costs in the whole program.
The profiler's attribution of kernels to parts misled here (README, performance): a part the
profiler gave a fifth of the time to saved nothing when its reverse pass was made cheaper.

One process, one device, float32, the tuning loss over W, K, alpha_max
(``benchmarks.gradient.tuning_problem``). Every program is compiled first (compile time apart), then all are
timed alternately, ``repeats`` times, so each meets the same moments of a noisy machine. The record
has the forward's and the full gradient's best times and, for each cut, its best time, the mean of
its paired speed-ups over the full gradient with two standard errors, its time over the
forward's, whether its gradient differs from the full one (where it does not, the part passed no
cotangent in these scenarios: a damper that never engaged, say) and how far its loss is from the
full program's (a cut leaves the values; XLA may round a differently fused program differently).
"""

from __future__ import annotations

import contextlib
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

#: The context's fields that the obstacle terms fill.
OBSTACLE_FIELDS = ("clearance", "n_dot_h", "normal_x", "normal_y")

#: name -> (what is cut, where: ``(module or class path, attribute)`` or the context's fields).
CUTS: dict[str, tuple[str, tuple]] = {
    "context": ("every field of the constraints' context (make_context)", ("context", None)),
    "context_obstacles": ("the context's obstacle terms (clearances, normals, n.h)", ("context", OBSTACLE_FIELDS)),
    "clearance": ("the context's clearances", ("context", ("clearance",))),
    "normals": ("the context's normals and n.h", ("context", ("n_dot_h", "normal_x", "normal_y"))),
    "manipulability": ("the context's manipulabilities", ("context", ("manipulability", "arm_manipulability"))),
    "context_configuration": ("the context's configuration and arm terms (ctx.q, ctx.arm)", ("context", ("q", "arm"))),
    "context_gains": ("the gains as the constraints read them (ctx.gains)", ("context", ("gains",))),
    "bounds": ("the damped bounds (input_bounds)", ("jaxmobman.controllers.paper:PaperController", "input_bounds")),
    "input_gradients": ("the constraints' input gradients", ("jaxmobman.model.linalg:ScalarForm", "input_gradients")),
    "tangential": ("the tangential input", ("jaxmobman.controllers.paper:PaperController", "_tangential_input")),
    "pseudo_inverse": ("the pseudo-inverse", ("jaxmobman.model.linalg:ScalarForm", "pseudo_inverse")),
    "set_point": ("the set-point filter", ("jaxmobman.controllers.paper:PaperController", "_set_point")),
    "slowing": ("the directional slowing", ("jaxmobman.controllers.paper:PaperController", "slow_towards_constraints")),
}


def check_cuts(names: list[str]) -> tuple[str, ...]:
    """``names`` as a tuple, after checking each is a key of :data:`CUTS` and none repeats."""
    for name in names:
        if name not in CUTS:
            raise ValueError(f"--cuts: {name!r} is not a cut; expected some of {', '.join(CUTS)}")
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"--cuts = {','.join(names)!r}: expected distinct names, at least one")
    return tuple(names)


@contextlib.contextmanager
def cut(name: str):
    """While inside, the part ``name`` of :data:`CUTS` passes no cotangent (its outputs under
    ``jax.lax.stop_gradient``); its values are unchanged."""
    import importlib

    import jax

    from jaxmobman.controllers import paper

    where, what = CUTS[name][1]
    if where == "context":
        owner, attr = paper, "make_context"  # what PaperController.law_terms calls, twice a step
        original = paper.make_context

        def stopped(*args, **kwargs):
            ctx = original(*args, **kwargs)
            if what is None:
                return jax.lax.stop_gradient(ctx)
            return ctx._replace(**{f: jax.lax.stop_gradient(getattr(ctx, f)) for f in what})

    else:
        module, cls = where.split(":")
        owner, attr = getattr(importlib.import_module(module), cls), what
        original = getattr(owner, attr)

        def stopped(*args, **kwargs):
            return jax.lax.stop_gradient(original(*args, **kwargs))

    setattr(owner, attr, stopped)
    try:
        yield
    finally:
        setattr(owner, attr, original)


def run(n: int = 1024, horizon: int = 300, repeats: int = 5, cuts: tuple[str, ...] = tuple(CUTS), log=print) -> dict:
    """The record (see the module docstring)."""
    import dataclasses

    import jax
    import jax.flatten_util
    import numpy as np

    from benchmarks.gradient import tuning_problem
    from jaxmobman.tune import problem as tune_problem

    robot, base, theta, batch, problem = tuning_problem(n, horizon)
    plain = dataclasses.replace(problem, checkpoint=False)

    def program(name: str) -> Callable:
        """A new function for each program, so ``jax.jit`` traces each afresh (under its cut)."""
        if name == "forward":  # as benchmarks/gradient.py times it
            return lambda th, sc: tune_problem.batch_loss(plain, robot, base, th, sc)
        return jax.value_and_grad(lambda th, sc: tune_problem.batch_loss(problem, robot, base, th, sc))

    record = {"benchmark": "gradient_cuts", "n": n, "horizon": horizon, "repeats": repeats, "dtype": "float32"}
    programs: dict[str, Callable] = {}
    for name, tracing in [("forward", None), ("gradient", None)] + [(c, c) for c in cuts]:
        t0 = time.perf_counter()
        with cut(tracing) if tracing else contextlib.nullcontext():
            programs[name] = jax.jit(program(name)).lower(theta, batch).compile()
        record[name] = {"compile_s": time.perf_counter() - t0}
        if tracing:
            record[name]["what"] = CUTS[name][0]
    outputs = {name: jax.block_until_ready(c(theta, batch)) for name, c in programs.items()}  # the warm-up
    times: dict[str, list[float]] = {name: [] for name in programs}
    for _ in range(repeats):
        for name, compiled in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(theta, batch))
            times[name].append(time.perf_counter() - t0)
    full = jax.flatten_util.ravel_pytree(outputs["gradient"][1])[0]
    for name in programs:
        record[name]["s"] = min(times[name])
    record["gradient"]["over_forward"] = record["gradient"]["s"] / record["forward"]["s"]
    log(
        f"N = {n}, T = {horizon}, best of {repeats}: forward {record['forward']['s']:.3f} s, "
        f"gradient {record['gradient']['s']:.3f} s ({record['gradient']['over_forward']:.2f}x)"
    )
    for name in cuts:
        speedups = [g / c for g, c in zip(times["gradient"], times[name])]
        spread = 2 * statistics.stdev(speedups) / math.sqrt(len(speedups)) if len(speedups) > 1 else float("nan")
        grads = jax.flatten_util.ravel_pytree(outputs[name][1])[0]
        record[name] |= {
            "speedup_mean": statistics.fmean(speedups),
            "speedup_2se": spread,
            "over_forward": record[name]["s"] / record["forward"]["s"],
            "gradient_changed": bool(np.any(grads != full)),
            "loss_relative_change": float(abs(outputs[name][0] / outputs["gradient"][0] - 1.0)),
        }
        r = record[name]
        unchanged = "" if r["gradient_changed"] else "; the gradient did not change"
        log(
            f"  cut at {r['what']}: {r['speedup_mean']:.2f}x +- {r['speedup_2se']:.2f} "
            f"(gradient / forward {r['over_forward']:.2f}x){unchanged}"
        )
    return record


def main(argv: list[str] | None = None) -> int:
    import argparse

    from jaxmobman.runtime.argtypes import positive_int

    parser = argparse.ArgumentParser(prog="benchmarks/gradient_cuts.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=positive_int("--n"), default=1024)
    parser.add_argument("--horizon", type=positive_int("--horizon"), default=300)
    parser.add_argument("--repeats", type=positive_int("--repeats"), default=5)
    parser.add_argument("--cuts", default=",".join(CUTS), help=f"comma-separated, of: {', '.join(CUTS)} (default all)")
    parser.add_argument("--out", default="runs/bench_gradient_cuts.json")
    args = parser.parse_args(argv)
    try:
        cuts = check_cuts(args.cuts.split(","))
    except ValueError as e:
        parser.error(str(e))
    from benchmarks import write_record

    return write_record(args.out, run(args.n, args.horizon, args.repeats, cuts))


if __name__ == "__main__":
    sys.exit(main())
