"""Where the sweep program spends a control step: kernels, transcendentals, time per part of the law.

    python benchmarks/profile_sweep.py [--controller paper] [--n 128] [--horizon 500] [--out FILE]

In one process, on one device, float32, for the program a sweep runs on one device's slice of a
chunk (``n`` scenarios, the default chunk of 256 over two devices gives 128):

1. **What XLA made of it** (the optimised HLO of the compiled program): the kernels (fusions and
   other thunks) the scan body runs per control step, the inner actuator loop counted once per
   substep, and the transcendental operations per step (sine, cosine, exponentials, logarithms,
   square roots, divisions), each an elementwise loop over the scenarios; and **what it
   recomputes**: the elementwise operations a step executes in its kernels against the distinct
   operations of the step just before the fusion pass (XLA's dump of that pass, which the script
   asks for), by part of the step.
2. **Where the time goes**: every function of the controller, constraint, plant and kinematics
   modules is wrapped in a ``jax.named_scope`` while the program is traced (this script only; the
   compiled code is the same), the program runs once under ``jax.profiler``, and the kernels'
   time is summed by the outermost scope below the controller's and plant's ``step``.
3. **One core or two**: the rate of the same compiled program with the process pinned to one core,
   and free to use every core (one XLA device runs its kernels on a pool of threads).

The profile needs ``XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true``, which the script sets before
JAX starts. Timings under the profiler are inflated; compare the shares, not the seconds.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import functools
import glob
import importlib
import inspect
import math
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))

#: Modules whose functions get a named scope (the law, its constraints, the plant, the kinematics).
SCOPED = (
    "jaxmobman.controllers.paper",
    "jaxmobman.controllers.wholebody",
    "jaxmobman.plants.kinematic",
    "jaxmobman.model.setpoint",
    "jaxmobman.model.arbitration",
    "jaxmobman.constraints.base",
    "jaxmobman.constraints.obstacle",
    "jaxmobman.constraints.joint_limit",
    "jaxmobman.constraints.manipulability",
    "jaxmobman.model.linalg",
    "jaxmobman.model.kinematics",
    "jaxmobman.model.law",
    "jaxmobman.core.boxqp",
    "jaxmobman.eval.metrics",
)
#: HLO operations counted as transcendental (or as costly as one).
TRANSCENDENTAL = (
    "sine",
    "cosine",
    "exponential",
    "exponential-minus-one",
    "log",
    "log-plus-one",
    "sqrt",
    "rsqrt",
    "atan2",
    "tanh",
    "logistic",
    "power",
    "divide",
)
_PREFIX = "S:"


def install_scopes() -> None:
    """Wrap every function and method of :data:`SCOPED` in a named scope ``S:module.name`` (and
    rebind the names other modules imported), so the kernels can be attributed to the law's parts."""
    import jax

    def wrap(fn, name):
        @functools.wraps(fn)
        def scoped(*args, **kwargs):
            with jax.named_scope(_PREFIX + name):
                return fn(*args, **kwargs)

        return scoped

    wrapped = {}
    for module_name in SCOPED:
        module = importlib.import_module(module_name)
        short = module_name.rsplit(".", 1)[-1]
        for key, value in list(vars(module).items()):
            if inspect.isfunction(value) and value.__module__ == module_name:
                wrapped[(module_name, key)] = wrap(value, f"{short}.{key}")
                setattr(module, key, wrapped[(module_name, key)])
            elif inspect.isclass(value) and value.__module__ == module_name:
                for attr, fn in list(vars(value).items()):
                    if inspect.isfunction(fn) and not attr.startswith("__"):
                        setattr(value, attr, wrap(fn, f"{short}.{value.__name__}.{attr}"))
    for module_name in SCOPED:  # names imported from another scoped module
        module = importlib.import_module(module_name)
        for key, value in list(vars(module).items()):
            if inspect.isfunction(value) and (value.__module__, value.__name__) in wrapped:
                setattr(module, key, wrapped[(value.__module__, value.__name__)])


def _computations(hlo: str) -> dict[str, list[str]]:
    comps, current = {}, None
    for line in hlo.splitlines():
        head = re.match(r"^(ENTRY )?%(\S+) .*\{$", line)
        if head:
            current = head.group(2)
            comps[current] = []
        elif line.startswith("}"):
            current = None
        elif current is not None:
            comps[current].append(line)
    return comps


def _op(line: str) -> str | None:
    found = re.search(r"= .*? ([a-z][\w-]*)\(", line.split(", metadata")[0])
    return found.group(1) if found else None


def hlo_counts(hlo: str, substeps: int) -> dict:
    """Kernels and transcendental operations per control step of the outer scan's body."""
    comps = _computations(hlo)

    def trip(line):
        found = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
        return int(found.group(1)) if found else None

    def count(name, weight=1) -> collections.Counter:
        total = collections.Counter()
        for line in comps[name]:
            op = _op(line)
            if op is None or op in ("parameter", "constant", "get-tuple-element", "tuple", "bitcast"):
                continue
            if op == "while":
                n = trip(line) or substeps
                total += count(_body_of(line), weight * n)
                continue
            if op in ("fusion", "call"):
                callee = re.search(r"(calls|to_apply)=%([^,\s]+)", line).group(2)
                total["kernels"] += weight
                for inner in comps[callee]:
                    inner_op = _op(inner)
                    if inner_op in TRANSCENDENTAL:
                        total[inner_op] += weight
                continue
            total["kernels"] += weight
            if op in TRANSCENDENTAL:
                total[op] += weight
        return total

    counts = count(_step_body(comps))
    return {"kernels_per_step": counts.pop("kernels", 0), "transcendentals_per_step": dict(counts)}


def _body_of(line: str) -> str:
    return re.search(r"body=%([^,\s]+)", line).group(1)


def _step_body(comps: dict[str, list[str]]) -> str:
    """The computation of one control step: of the loops not nested in another, the longest body
    (the scan of the last, shorter block of steps; the full blocks' step loop is nested in the
    blocks' loop)."""
    return max(_top_loops(comps), key=lambda b: len(comps[b]))


def _top_loops(comps: dict[str, list[str]]) -> list[str]:
    """The bodies of the loops not nested in another loop."""
    whiles = [line for name in comps for line in comps[name] if _op(line) == "while"]
    bodies = {_body_of(line) for line in whiles}
    inner = {_body_of(line) for name in bodies for line in comps[name] if _op(line) == "while"}
    return sorted(b for b in bodies if b not in inner)


#: The elementwise arithmetic of HLO that :func:`recomputation` counts (not the operations that
#: move data: slices, concatenations, updates of the stacked rows, copies).
ELEMENTWISE = (
    *TRANSCENDENTAL,
    "add",
    "subtract",
    "multiply",
    "negate",
    "abs",
    "sign",
    "maximum",
    "minimum",
    "clamp",
    "compare",
    "select",
    "and",
    "or",
    "xor",
    "not",
    "convert",
    "floor",
    "ceil",
    "round-nearest-even",
    "round-nearest-afz",
    "remainder",
    "is-finite",
)


def recomputation(before_fusion: str, optimised: str, substeps: int, n: int, every_loop: bool = False) -> dict:
    """What XLA's fusion recomputes: the elementwise operations (:data:`ELEMENTWISE`) a control
    step executes per scenario (every fused kernel's operations, each weighted by its elements
    over the ``n`` scenarios, so an operation on a scenario's tangents of 7 numbers counts 7; the actuator loop
    counted once per substep) against the distinct operations of the same step just before the
    fusion pass, in all and by part of the step (the outermost named scope below a step, as for
    the time shares). ``every_loop``: the step is the body of every loop not nested in another,
    summed (a gradient's forward and reverse scans, each over every control step)."""

    def elements(line: str) -> float:
        found = re.search(r"= [a-z]+\d*\[([\d,]*)\]", line)
        dims = [int(d) for d in found.group(1).split(",") if d] if found else []
        return math.prod(dims) / n

    def tally(hlo: str) -> collections.Counter:
        comps = _computations(hlo)
        total = collections.Counter()

        def count(name, weight):
            for line in comps[name]:
                op = _op(line)
                if op == "while":
                    found = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                    count(_body_of(line), weight * (int(found.group(1)) if found else substeps))
                elif op in ("fusion", "call"):
                    count(re.search(r"(calls|to_apply)=%([^,\s]+)", line).group(2), weight)
                elif op in ELEMENTWISE:
                    found = re.search(r'op_name="([^"]+)"', line)
                    scopes = found.group(1).split("/") if found else []
                    part = _part([s[len(_PREFIX) :] for s in scopes if s.startswith(_PREFIX)])
                    total[part] += weight * elements(line)

        for body in _top_loops(comps) if every_loop else [_step_body(comps)]:
            count(body, 1)
        return total

    executed, distinct = tally(optimised), tally(before_fusion)
    return {
        "ops_per_step_executed": sum(executed.values()),
        "ops_per_step_distinct": sum(distinct.values()),
        "ops_by_part": {k: [executed[k], distinct.get(k, 0)] for k, _ in executed.most_common()},
    }


def _part(path: list[str]) -> str:
    """The part of the step a kernel or an operation of scopes ``path`` belongs to: the outermost
    scope below a step (the law's parts, the plant's loop)."""
    inner = [s for s in path if not s.endswith((".step", ".law_terms"))]
    if path:
        return inner[0] if inner else path[0]
    return OUTSIDE


OUTSIDE = "(outside the law: carries, trajectory, metrics)"


def _profile(compiled, args, n: int, horizon: int, hlo: str) -> dict:
    import jax
    from jax._src.lib import _profile_data

    scopes = {}
    for line in hlo.splitlines():
        head = re.match(r"\s*(ROOT )?%([\w.\-]+) = ", line)
        name = re.search(r'op_name="([^"]+)"', line)
        if head and name:
            scopes[head.group(2)] = [s[len(_PREFIX) :] for s in name.group(1).split("/") if s.startswith(_PREFIX)]
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            wall = time.perf_counter() - t0
        (path,) = glob.glob(folder + "/**/*.xplane.pb", recursive=True)
        data = _profile_data.ProfileData.from_file(path)
    by_part, unscoped, events = collections.Counter(), collections.Counter(), 0
    for plane in data.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLAEigen"):
                continue
            for event in line.events:
                if event.name.startswith(("ThunkExecutor", "while", "end: ")):
                    continue
                events += 1
                path = scopes.get(event.name, [])
                by_part[_part(path)] += event.duration_ns
                if not path:  # outside the law and the plant: the scan's carries and outputs, the metrics
                    unscoped[re.sub(r"[._]\d+$", "", event.name)] += event.duration_ns
    total = sum(by_part.values())
    return {
        "profiled_wall_s": wall,
        "kernel_events_per_step": events / horizon,
        "share_by_part": {k: v / total for k, v in by_part.most_common()},
        "outside_the_law_by_kernel": {k: v / total for k, v in unscoped.most_common(8)},
    }


def _rate(compiled, args, steps: int, repeats: int) -> float:
    import jax

    best = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best.append(time.perf_counter() - t0)
    return steps / min(best)


@contextlib.contextmanager
def fusion_dump():
    """A temporary folder into which XLA dumps the HLO around its fusion pass (for
    :func:`recomputation`), removed afterwards. Enter it before JAX's backend starts: XLA reads
    ``XLA_FLAGS`` once."""
    dump = tempfile.mkdtemp(prefix="fusion_hlo_")
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_dump_to={dump} --xla_dump_hlo_pass_re=^fusion$".strip()
    try:
        yield dump
    finally:
        shutil.rmtree(dump, ignore_errors=True)


def before_fusion(dump: str, hlo: str) -> str | None:
    """The program ``hlo``'s module just before XLA's fusion pass, from the dump folder ``dump``."""
    name = re.match(r"HloModule (\S+?),", hlo).group(1)
    found = sorted(glob.glob(os.path.join(dump, f"module_*.{name}.*before_fusion.txt")))
    return Path(found[-1]).read_text() if found else None


def run(
    controller: str = "paper", n: int = 128, horizon: int = 500, repeats: int = 3, log=print, dump: str | None = None
) -> dict:
    """The record; ``dump``: the folder XLA dumps the HLO of every pass named ``fusion`` into
    (``XLA_FLAGS=--xla_dump_to=DIR --xla_dump_hlo_pass_re=^fusion$``, as :func:`main` sets), for
    :func:`recomputation`; None leaves that part out."""
    install_scopes()
    import jax

    import jaxmobman as jm
    from jaxmobman.controllers import make_controller
    from jaxmobman.eval.sweep import sweep_function
    from jaxmobman.sim.batching import vmap_chunk
    from jaxmobman.sim.scenario import GeneratorConfig

    robot, gains, plant = jm.Robot(), jm.Gains(), jm.KinematicPlant()
    config = GeneratorConfig(horizon=horizon)
    scenarios = jm.random_scenarios(jax.random.key(0), n, config, robot)
    fn = vmap_chunk(sweep_function(plant, make_controller(controller), config.dt), 2)
    t0 = time.perf_counter()
    compiled = fn.lower(scenarios, robot, gains).compile()
    compile_s = time.perf_counter() - t0
    args = (scenarios, robot, gains)
    jax.block_until_ready(compiled(*args))
    hlo = compiled.as_text()
    record = {
        "benchmark": "profile_sweep",
        "controller": controller,
        "n": n,
        "horizon": horizon,
        "dtype": "float32",
        "compile_s": compile_s,
        **hlo_counts(hlo, plant.substeps),
    }
    before = None if dump is None else before_fusion(dump, hlo)
    if before is not None:
        record.update(recomputation(before, hlo, plant.substeps, n))
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    record["steps_per_s_free"] = _rate(compiled, args, n * horizon, repeats)
    if len(cores) > 1:
        os.sched_setaffinity(0, cores[:1])
        try:
            record["steps_per_s_one_core"] = _rate(compiled, args, n * horizon, repeats)
        finally:
            os.sched_setaffinity(0, cores)
    record.update(_profile(compiled, args, n, horizon, hlo))
    log(format_record(record))
    return record


def format_record(r: dict) -> str:
    t = r["transcendentals_per_step"]
    lines = [
        f"{r['controller']}: N = {r['n']} on one device, T = {r['horizon']}, compile {r['compile_s']:.1f} s",
        f"kernels per control step: {r['kernels_per_step']} in the HLO, "
        f"{r['kernel_events_per_step']:.0f} run under the profiler",
        "transcendentals per control step: " + ", ".join(f"{k} {v}" for k, v in sorted(t.items())),
        f"rate, one device: {r['steps_per_s_free'] / 1e6:.2f} M steps/s free"
        + (f", {r['steps_per_s_one_core'] / 1e6:.2f} M pinned to one core" if "steps_per_s_one_core" in r else ""),
        "share of kernel time by part of the step:",
    ]
    lines += [f"  {share:6.1%}  {part}" for part, share in list(r["share_by_part"].items())[:20]]
    if "ops_per_step_executed" in r:
        executed, distinct = r["ops_per_step_executed"], r["ops_per_step_distinct"]
        lines.append(
            f"elementwise operations per control step: {executed:.0f} executed, {distinct:.0f} distinct before "
            f"fusion ({executed / distinct:.2f}x: recomputed in the kernels that read them); most recomputed:"
        )
        parts = sorted(r["ops_by_part"].items(), key=lambda kv: kv[1][1] - kv[1][0])
        lines += [f"  {e:7.0f} executed, {d:6.0f} distinct  {part}" for part, (e, d) in parts[:8]]
    lines.append(
        "outside the law, by kernel: " + ", ".join(f"{k} {v:.1%}" for k, v in r["outside_the_law_by_kernel"].items())
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from jaxmobman.runtime.argtypes import positive_int
    from jaxmobman.runtime.devices import configure_host_devices

    parser = argparse.ArgumentParser(prog="benchmarks/profile_sweep.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--controller", default="paper")
    parser.add_argument("--n", type=positive_int("--n"), default=128, help="scenarios on the device (default 128)")
    parser.add_argument("--horizon", type=positive_int("--horizon"), default=500)
    parser.add_argument("--repeats", type=positive_int("--repeats"), default=3)
    parser.add_argument("--out", default="runs/profile_sweep.json")
    args = parser.parse_args(argv)
    if "xla_cpu_enable_xprof_traceme" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_cpu_enable_xprof_traceme=true".strip()
    configure_host_devices(1)
    from jaxmobman.controllers import CONTROLLERS

    if args.controller not in CONTROLLERS:
        parser.error(f"--controller = {args.controller!r}: expected one of {sorted(CONTROLLERS)}")
    with fusion_dump() as dump:
        record = run(args.controller, args.n, args.horizon, args.repeats, dump=dump)
    from benchmarks import write_record

    return write_record(args.out, record)


if __name__ == "__main__":
    sys.exit(main())
