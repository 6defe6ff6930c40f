"""A sweep's metrics streamed block by block against the same metrics of stored trajectories, side
by side in one process (``python benchmarks/streamed_metrics.py [--n 4096] [--horizon 2000]
[--chunk 1024] [--repeats 5] [--out FILE]``).

Both programs are a sweep's chunk program of the default controller on the kinematic plant, split
over every device as a sweep splits it: ``metrics.rollout_metrics`` (what ``jaxmobman sweep``
runs) and ``scenario_metrics`` of the stored ``_rollout``. They run alternately, ``--repeats``
times each over the same pre-drawn scenarios; the best and median rates are printed and written,
compilation apart.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def run(n: int = 4096, horizon: int = 2000, chunk: int = 1024, repeats: int = 5, log=print) -> dict:
    import jax

    import jaxmobman as jm
    from jaxmobman.closed_loop import _batched, _rollout, _round_chunk
    from jaxmobman.metrics import rollout_metrics, scenario_metrics
    from jaxmobman.scenario import GeneratorConfig, random_scenarios

    plant, controller, robot, gains = jm.KinematicPlant(), jm.PaperController(), jm.Robot(), jm.Gains()
    size = _round_chunk(chunk)
    config = GeneratorConfig(horizon=horizon)
    chunks = [random_scenarios(jax.random.key(0), size, config, robot, start=s) for s in range(0, n, size)]
    devices = jax.local_devices()
    per = size // len(devices)
    forms = {
        "streamed": lambda sc, r, g: rollout_metrics(plant, controller, r, g, sc),
        "stored": lambda sc, r, g: scenario_metrics(r, _rollout(plant, controller, r, g, sc), sc.dt),
    }
    timed, record = {}, {"n": len(chunks) * size, "horizon": horizon, "chunk": size, "devices": len(devices)}
    for name, fn in forms.items():
        batched = _batched(fn, 2)
        shared = [jax.device_put((robot, gains), d) for d in devices]
        t0 = time.perf_counter()
        compiled = [
            batched.lower(jax.device_put(chunks[0][:per], d), *shared[i]).compile() for i, d in enumerate(devices)
        ]
        record[f"{name}_compile_s"] = time.perf_counter() - t0
        placed = [[jax.device_put(c[i * per : (i + 1) * per], d) for i, d in enumerate(devices)] for c in chunks]

        def sweep(compiled=compiled, placed=placed, shared=shared):
            for parts in placed:
                jax.block_until_ready([compiled[i](x, *shared[i]) for i, x in enumerate(parts)])

        sweep()  # warm-up
        timed[name] = (sweep, [])
    for _ in range(repeats):  # alternately, so both meet the same moments of a noisy machine
        for sweep, rates in timed.values():
            t0 = time.perf_counter()
            sweep()
            rates.append(record["n"] * horizon / (time.perf_counter() - t0))
    for name, (_, rates) in timed.items():
        record[f"{name}_env_steps_per_s"] = max(rates)
        record[f"{name}_env_steps_per_s_median"] = statistics.median(rates)
        record[f"{name}_env_steps_per_s_all"] = rates
    record["ratio_streamed_vs_stored"] = record["streamed_env_steps_per_s"] / record["stored_env_steps_per_s"]
    log(
        f"N = {record['n']}, T = {horizon}, chunks of {size} on {len(devices)} device(s), best of {repeats}: "
        f"streamed {record['streamed_env_steps_per_s'] / 1e6:.2f} M control steps/s, "
        f"stored {record['stored_env_steps_per_s'] / 1e6:.2f} M ({record['ratio_streamed_vs_stored']:.2f}x); "
        f"medians {record['streamed_env_steps_per_s_median'] / 1e6:.2f} M and "
        f"{record['stored_env_steps_per_s_median'] / 1e6:.2f} M"
    )
    return record


def main(argv: list[str] | None = None) -> int:
    from jaxmobman.cli import _positive_int, configure_host_devices  # stdlib only until called

    parser = argparse.ArgumentParser(prog="benchmarks/streamed_metrics.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=_positive_int("--n"), default=4096)
    parser.add_argument("--horizon", type=_positive_int("--horizon"), default=2000)
    parser.add_argument("--chunk", type=_positive_int("--chunk"), default=1024)
    parser.add_argument("--repeats", type=_positive_int("--repeats"), default=5)
    parser.add_argument("--out", default="runs/bench_streamed.json")
    args = parser.parse_args(argv)
    configure_host_devices()  # one device per core, as a sweep has (no compilation cache: compile times stay)
    record = run(args.n, args.horizon, args.chunk, args.repeats)
    from benchmarks import write_record

    return write_record(args.out, record)


if __name__ == "__main__":
    sys.exit(main())
