"""Gradient tuning against CMA-ES and random search on the same scenarios and budget.

    python experiments/tune_compare.py --out runs/tune_compare

A thin wrapper of :func:`jaxmobman.tuning.compare_methods`: runs the three methods on one
training set and one validation set, evaluates the defaults and each method's best gains with the
exact metrics on a held-out set of ``--n-test`` scenarios, and writes ``results.json``,
``tuning_curves.png`` and one folder per method. Gradient-free methods get ``--budget-ratio``
times the gradient run's rollouts. An interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/tune_compare")
    parser.add_argument("--iterations", type=int, default=120, help="gradient steps")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--popsize", type=int, default=8)
    parser.add_argument("--budget-ratio", type=float, default=5.0, help="gradient-free rollouts / gradient rollouts")
    parser.add_argument("--n-train", type=int, default=512)
    parser.add_argument("--n-val", type=int, default=256)
    parser.add_argument("--n-test", type=int, default=2048)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--validate-every", type=int, default=10)
    args = parser.parse_args(argv)

    from jaxmobman.cli import configure_runtime

    configure_runtime()
    from jaxmobman.tuning import compare_methods, format_comparison

    kwargs = {k: v for k, v in vars(args).items() if k != "out"}
    results = compare_methods(args.out, **kwargs)
    print(format_comparison(results))
    print(f"wrote {Path(args.out) / 'results.json'} and {Path(args.out) / 'tuning_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
