"""The sweep program with ``jaxmobman.core.trig``'s sines and cosines against the C library's, side by side
in one process (``python benchmarks/trig.py [--n 2048] [--horizon 1000] [--chunk 1024] [--repeats 10]
[--out FILE]``).

Both programs are a sweep's chunk program of the default controller on the kinematic plant, split
over every device as a sweep splits it: as the package traces it (``vectorised``), and traced with
``jnp.sin`` and ``jnp.cos`` in place of ``trig.sincos``'s polynomials (``libm``: XLA's CPU backend
makes each a call of the C library's scalar ``sinf`` or ``cosf``). They run alternately,
``--repeats`` times each over the same pre-drawn scenarios; the best and median rates, compilation
apart, and the largest difference of any metric between the two are printed and written.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE.parent) not in sys.path:
    sys.path.insert(0, str(HERE.parent))


@contextlib.contextmanager
def c_library_trigonometry():
    """Trace ``trig.sincos`` as ``jnp.sin`` and ``jnp.cos`` (the form before ``jaxmobman.core.trig``)."""
    import jax.numpy as jnp

    from jaxmobman.core import trig

    kept = trig._reduced
    trig._reduced = lambda x: (jnp.sin(x), jnp.cos(x))
    try:
        yield
    finally:
        trig._reduced = kept


def run(n: int = 2048, horizon: int = 1000, chunk: int = 1024, repeats: int = 10, log=print) -> dict:
    import jax

    import jaxmobman as jm
    from benchmarks import alternate, describe
    from jaxmobman.eval.sweep import sweep_function

    fn = sweep_function(jm.KinematicPlant(), jm.PaperController(), jm.GeneratorConfig().dt)
    forms = {"libm": (fn, c_library_trigonometry), "vectorised": (fn, None)}
    record, results = alternate(forms, n, horizon, chunk, repeats)
    pairs = zip(jax.tree.leaves(results["libm"]), jax.tree.leaves(results["vectorised"]))
    record["max_metric_difference"] = max(
        float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))) for a, b in pairs
    )
    record["ratio_vectorised_vs_libm"] = record["vectorised_env_steps_per_s"] / record["libm_env_steps_per_s"]
    log(
        f"{describe(record, 'vectorised', 'libm', repeats)}; "
        f"largest metric difference {record['max_metric_difference']:.2g}"
    )
    return record


def main(argv: list[str] | None = None) -> int:
    from benchmarks import side_by_side_main

    return side_by_side_main(
        argv, "benchmarks/trig.py", __doc__, run, "runs/bench_trig.json", n=2048, horizon=1000, chunk=1024, repeats=10
    )


if __name__ == "__main__":
    sys.exit(main())
