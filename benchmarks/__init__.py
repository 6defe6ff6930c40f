"""The benchmark scripts (each runs as ``python benchmarks/NAME.py``) and what their commands share."""

from __future__ import annotations

import contextlib
import statistics
import time
from pathlib import Path


def write_record(out: str | Path, record: dict) -> int:
    """Write a benchmark's ``record`` to the JSON file ``out`` (atomically), say so; the exit status 0."""
    from jaxmobman.runtime.files import write_json

    out = Path(out)
    write_json(out, record)
    print(f"wrote {out}")
    return 0


def alternate(forms: dict, n: int, horizon: int, chunk: int, repeats: int) -> tuple[dict, dict]:
    """Time sweep chunk programs side by side, alternately, over the same pre-drawn scenarios.

    ``forms`` maps a name to ``(fn, tracing)``: ``fn(scenario, robot, gains)`` a single-scenario
    function, ``tracing`` a context manager factory entered while it is traced and compiled (or
    None). Each is split over every device as a sweep splits a chunk of ``chunk``. Returns
    ``(record, results)``: the record holds each form's compile time, best and median rate (control
    steps/s) and every rate; ``results`` each form's outputs (a list per chunk of a list per device).
    """
    import jax

    import jaxmobman as jm
    from jaxmobman.sim.batching import round_chunk, vmap_chunk
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios

    robot, gains = jm.Robot(), jm.Gains()
    size = round_chunk(chunk)
    config = GeneratorConfig(horizon=horizon)
    chunks = [random_scenarios(jax.random.key(0), size, config, robot, start=s) for s in range(0, n, size)]
    devices = jax.local_devices()
    per = size // len(devices)
    timed, results, record = (
        {},
        {},
        {"n": len(chunks) * size, "horizon": horizon, "chunk": size, "devices": len(devices)},
    )
    for name, (fn, tracing) in forms.items():
        jax.clear_caches()  # every form traced afresh, under its own context
        batched = vmap_chunk(fn, 2)
        shared = [jax.device_put((robot, gains), d) for d in devices]
        t0 = time.perf_counter()
        with tracing() if tracing is not None else contextlib.nullcontext():
            compiled = [
                batched.lower(jax.device_put(chunks[0][:per], d), *shared[i]).compile() for i, d in enumerate(devices)
            ]
        record[f"{name}_compile_s"] = time.perf_counter() - t0
        placed = [[jax.device_put(c[i * per : (i + 1) * per], d) for i, d in enumerate(devices)] for c in chunks]

        def sweep(compiled=compiled, placed=placed, shared=shared):
            return [
                jax.block_until_ready([compiled[i](x, *shared[i]) for i, x in enumerate(parts)]) for parts in placed
            ]

        results[name] = sweep()  # the warm-up
        timed[name] = (sweep, [])
    for _ in range(repeats):  # alternately, so every form meets the same moments of a noisy machine
        for sweep, rates in timed.values():
            t0 = time.perf_counter()
            sweep()
            rates.append(record["n"] * horizon / (time.perf_counter() - t0))
    for name, (_, rates) in timed.items():
        record[f"{name}_env_steps_per_s"] = max(rates)
        record[f"{name}_env_steps_per_s_median"] = statistics.median(rates)
        record[f"{name}_env_steps_per_s_all"] = rates
    return record, results


def describe(record: dict, first: str, second: str, repeats: int) -> str:
    """One line of :func:`alternate`'s record for forms ``first`` and ``second``: best rates, their
    ratio and the medians."""
    best = [record[f"{name}_env_steps_per_s"] / 1e6 for name in (first, second)]
    median = [record[f"{name}_env_steps_per_s_median"] / 1e6 for name in (first, second)]
    return (
        f"N = {record['n']}, T = {record['horizon']}, chunks of {record['chunk']} on {record['devices']} device(s), "
        f"best of {repeats}: {first} {best[0]:.2f} M control steps/s, {second} {best[1]:.2f} M "
        f"({best[0] / best[1]:.2f}x); medians {median[0]:.2f} M and {median[1]:.2f} M"
    )


def side_by_side_main(argv, prog: str, doc: str, run, out: str, **defaults) -> int:
    """The command of a script of :func:`alternate`: ``--n``, ``--horizon``, ``--chunk``,
    ``--repeats`` (``defaults`` for each) and ``--out`` (default ``out``); runs ``run(n, horizon,
    chunk, repeats)`` on one device per core, as a sweep has, and writes its record."""
    import argparse

    from jaxmobman.runtime.argtypes import positive_int
    from jaxmobman.runtime.devices import configure_host_devices

    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    for flag in ("n", "horizon", "chunk", "repeats"):
        parser.add_argument(f"--{flag}", type=positive_int(f"--{flag}"), default=defaults[flag])
    parser.add_argument("--out", default=out)
    args = parser.parse_args(argv)
    configure_host_devices()  # no compilation cache: compile times stay compile times
    return write_record(args.out, run(args.n, args.horizon, args.chunk, args.repeats))
