"""The controller comparison: the paper's scheme (2006 form and fixed), the whole-body QP and the
paper's command certified by the QP, on the same robot, operators and obstacle fields.

    python experiments/compare_controllers.py --out runs/compare              # the full study
    python experiments/compare_controllers.py --out runs/compare --n 512 --factorial-n 0 --hard-n 0 --mujoco-n 0

A thin wrapper of :mod:`jaxmobman.studies.compare`. For every controller of ``--controllers``: a sweep of the
same ``--n`` random scenarios (seed ``--seed``); the obstacle density x aggressiveness factorial
(``--factorial-n`` a cell); the hard fields of :data:`jaxmobman.studies.ablation.HARD_GENERATORS`
(``--hard-n`` each); ``--mujoco-n`` scenarios on the C MuJoCo tier; the tracking RMSE over the
scenarios every controller succeeds on; each controller's typical failure replayed (gallery.png).
Writes ``table.md``, ``results.json``, ``comparison.png``, ``gallery.png``, ``factorial.md``,
``hard.md``, ``mujoco.md`` and their JSON. An interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from jaxmobman.studies.compare import COMPARED

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/compare")
    parser.add_argument("--n", type=int, default=4096, help="scenarios per controller (default 4096)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=2000, help="control steps per scenario (default 2000)")
    parser.add_argument("--controllers", default=",".join(COMPARED), help=f"comma-separated (default {COMPARED})")
    parser.add_argument("--factorial-n", type=int, default=1024, help="scenarios per factorial cell (0: skip)")
    parser.add_argument("--hard-n", type=int, default=1024, help="scenarios per hard field and controller (0: skip)")
    parser.add_argument("--mujoco-n", type=int, default=256, help="scenarios on the C MuJoCo tier (0: skip)")
    parser.add_argument("--record", default=None, help="also write the rows as a stamped record (docs/records/)")
    args = parser.parse_args(argv)
    if args.n < 1 or args.horizon < 1 or min(args.factorial_n, args.hard_n, args.mujoco_n) < 0:
        parser.error("--n and --horizon must be >= 1; --factorial-n, --hard-n and --mujoco-n >= 0")

    from jaxmobman.runtime.devices import configure_runtime

    configure_runtime()
    import matplotlib

    matplotlib.use("Agg")
    from jaxmobman.sim.scenario import GeneratorConfig
    from jaxmobman.studies import ablation, compare
    from jaxmobman.viz import plots

    try:
        forms = compare.controllers(tuple(s.strip() for s in args.controllers.split(",") if s.strip()))
    except ValueError as exc:
        parser.error(f"--controllers: {exc}")
    out = Path(args.out)
    generator = GeneratorConfig(horizon=args.horizon)
    rows = compare.run_comparison(out / "sweeps", n=args.n, seed=args.seed, forms=forms, generator=generator)
    paired, count = compare.paired_tracking(out / "sweeps", list(forms))
    table = compare.comparison_table(rows, paired)
    note = f"\n\nTracking RMSE, all succeed: over the {count} of {args.n} scenarios every controller succeeds on.\n"
    (out / "table.md").write_text(table + note)
    (out / "results.json").write_text(json.dumps({"rows": rows, "paired_rmse": paired, "paired_n": count}, indent=1))
    if args.record:
        from jaxmobman.runtime.provenance import write_record

        data = {"n": args.n, "seed": args.seed, "horizon": args.horizon, "rows": rows, "paired_rmse": paired}
        write_record(args.record, {**data, "paired_n": count}, "python experiments/compare_controllers.py", argv)
    plots.ablation_figure(rows, path=out / "comparison.png")
    compare.failure_gallery(out / "sweeps", forms, seed=args.seed, generator=generator, path=out / "gallery.png")
    print(table + note)
    print(json.dumps(compare.typical_failures(out / "sweeps", list(forms)), indent=1))
    if args.factorial_n:
        result = compare.run_factorial(out / "factorial", n=args.factorial_n, seed=args.seed, forms=forms)
        (out / "factorial.json").write_text(json.dumps(result, indent=1))
        text = ablation.factorial_table(result, rates=("success", "collision", "tracking_failure"))
        (out / "factorial.md").write_text(text + "\n")
        print(text)
    if args.hard_n:
        hard = compare.run_hard(out / "hard", n=args.hard_n, seed=args.seed, forms=forms)
        (out / "hard.json").write_text(json.dumps(hard, indent=1))
        text = ablation.hard_table(hard)
        (out / "hard.md").write_text(text + "\n")
        print(text)
    if args.mujoco_n:
        tier_rows = compare.run_comparison(
            out / "mujoco", n=args.mujoco_n, seed=args.seed, forms=forms, generator=generator, tier="mujoco"
        )
        text = compare.comparison_table(tier_rows)
        (out / "mujoco.md").write_text(text + "\n")
        print(text)
    print(f"wrote {out}/table.md, results.json, comparison.png, gallery.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
