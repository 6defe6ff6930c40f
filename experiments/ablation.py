"""Ablation of the controller's fixes on the same scenarios, and the density x aggressiveness factorial.

    python experiments/ablation.py --out runs/ablation            # 4096 scenarios, 18 variants, ~6 min
    python experiments/ablation.py --out runs/ablation --n 512     # a quick look

A thin wrapper of :mod:`jaxmobman.studies.ablation`: the 2006 form, each fix alone, every fix and every fix
but one, each a sweep of the same ``--n`` scenarios (seed ``--seed``); then the obstacle density x
aggressiveness factorial for the 2006 form and the default (``--factorial-n`` scenarios a cell), and
both on operators and fields well beyond the generator's defaults (``--hard-n`` scenarios each,
:data:`jaxmobman.studies.ablation.HARD_GENERATORS`; ``hard.md``).
Writes ``results.json``, ``table.md``, ``factorial.json``, ``factorial.md``, ``ablation.png`` and
``factorial_<form>.png``. An interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/ablation")
    parser.add_argument("--n", type=int, default=4096, help="scenarios per variant (default 4096)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--factorial-n", type=int, default=1024, help="scenarios per factorial cell (0: skip)")
    parser.add_argument("--hard-n", type=int, default=1024, help="scenarios per hard field and form (0: skip)")
    parser.add_argument(
        "--record", default=None, help="also write the variants' rows as a stamped record (docs/records/)"
    )
    args = parser.parse_args(argv)
    if args.n < 1 or args.factorial_n < 0 or args.hard_n < 0:
        parser.error("--n must be >= 1, --factorial-n and --hard-n >= 0")

    from jaxmobman.studies import ablation
    from jaxmobman.viz import plots

    out = Path(args.out)
    rows = ablation.run_ablation(out, n=args.n, seed=args.seed)
    table = ablation.ablation_table(rows)
    (out / "table.md").write_text(table + "\n")
    plots.ablation_figure(rows, path=out / "ablation.png")
    print(table)
    if args.record:
        from jaxmobman.runtime.provenance import write_record

        write_record(
            args.record, {"n": args.n, "seed": args.seed, "rows": rows}, "python experiments/ablation.py", argv
        )
    if args.factorial_n:
        result = ablation.run_factorial(out / "factorial", n=args.factorial_n, seed=args.seed)
        (out / "factorial.json").write_text(json.dumps(result, indent=1))
        text = ablation.factorial_table(result, rates=("success", "collision", "joint_limit_violation"))
        (out / "factorial.md").write_text(text + "\n")
        import matplotlib.pyplot as plt

        for label, rows_f in result.items():
            fig_f = plots.factorial_rates_figure(rows_f, "obstacle_fill", "aggressiveness")
            fig_f.suptitle(label)
            fig_f.tight_layout()
            fig_f.savefig(out / f"factorial_{label.replace(' ', '_')}.png", dpi=110)
            plt.close(fig_f)
        print(text)
    if args.hard_n:
        hard = ablation.run_hard(out / "hard", n=args.hard_n, seed=args.seed)
        (out / "hard.json").write_text(json.dumps(hard, indent=1))
        text = ablation.hard_table(hard)
        (out / "hard.md").write_text(text + "\n")
        print(text)
    print(f"wrote {out}/table.md, results.json, ablation.png" + (", factorial.md" if args.factorial_n else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
