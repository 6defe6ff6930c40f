"""A sweep's metrics streamed block by block against the same metrics of stored trajectories, side
by side in one process (``python benchmarks/streamed_metrics.py [--n 4096] [--horizon 2000]
[--chunk 1024] [--repeats 5] [--out FILE]``).

Both programs are a sweep's chunk program of the default controller on the kinematic plant, split
over every device as a sweep splits it: ``metrics.rollout_metrics`` (what ``jaxmobman sweep``
runs) and ``scenario_metrics`` of the stored ``traced_rollout``. They run alternately, ``--repeats``
times each over the same pre-drawn scenarios; the best and median rates are printed and written,
compilation apart.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


def run(n: int = 4096, horizon: int = 2000, chunk: int = 1024, repeats: int = 5, log=print) -> dict:
    import jaxmobman as jm
    from benchmarks import alternate, describe
    from jaxmobman.eval.metrics import rollout_metrics, scenario_metrics
    from jaxmobman.sim.rollout import traced_rollout

    plant, controller = jm.KinematicPlant(), jm.PaperController()
    forms = {
        "streamed": (lambda sc, r, g: rollout_metrics(plant, controller, r, g, sc), None),
        "stored": (lambda sc, r, g: scenario_metrics(r, traced_rollout(plant, controller, r, g, sc), sc.dt), None),
    }
    record, _ = alternate(forms, n, horizon, chunk, repeats)
    record["ratio_streamed_vs_stored"] = record["streamed_env_steps_per_s"] / record["stored_env_steps_per_s"]
    log(describe(record, "streamed", "stored", repeats))
    return record


def main(argv: list[str] | None = None) -> int:
    from benchmarks import side_by_side_main

    return side_by_side_main(
        argv,
        "benchmarks/streamed_metrics.py",
        __doc__,
        run,
        "runs/bench_streamed.json",
        n=4096,
        horizon=2000,
        chunk=1024,
        repeats=5,
    )


if __name__ == "__main__":
    sys.exit(main())
