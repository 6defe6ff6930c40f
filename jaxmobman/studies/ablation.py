"""The ablation study of the controller's fixes: each alone, all together, all but one, on the same scenarios.

:data:`~jaxmobman.controllers.paper.FIXES` names the switches of :class:`~jaxmobman.controllers.paper.PaperController`
that change how the paper's scheme keeps its constraints. :func:`run_ablation` runs one sweep per
variant over the *same* scenarios (same seed, so every difference is the controller's):

- ``2006 form``: every fix off (:meth:`PaperController.original`);
- ``+ fix``: the 2006 form with that one fix on;
- ``all fixes``: the default controller;
- ``all but fix``: the default with that one fix off.

Each variant is a sweep folder of its own under ``out/`` (resumed if interrupted, skipped if
done), so the study can be stopped and continued. :func:`ablation_table` makes the Markdown table
(rates with 95 % Wilson intervals, speed ratio, tracking, acceleration), and
:func:`run_factorial` the obstacle density x aggressiveness factorial for the 2006 form and the
default.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

from jaxmobman.controllers.paper import FIXES, PaperController
from jaxmobman.eval.sweep import SweepConfig, factorial_sweep, finished_or_run
from jaxmobman.model.gains import Gains
from jaxmobman.runtime.files import atomic_write
from jaxmobman.sim.scenario import GeneratorConfig

#: The rates of the table, in its column order.
TABLE_RATES = ("success", "collision", "joint_limit_violation", "tracking_failure", "accel_violation")


def ablation_variants(fixes: tuple[str, ...] = FIXES) -> dict[str, PaperController]:
    """``{label: controller}``: the 2006 form, each fix alone, every fix, every fix but one."""
    variants = {"2006 form": PaperController.original()}
    variants.update({f"+ {name}": PaperController.original(**{name: True}) for name in fixes})
    variants["all fixes"] = PaperController()
    variants.update({f"all but {name}": PaperController(**{name: False}) for name in fixes})
    return variants


def paper_forms() -> dict[str, PaperController]:
    """The two forms the factorial and the hard fields compare by default."""
    return {"2006 form": PaperController.original(), "all fixes": PaperController()}


def _folder(label: str) -> str:
    return label.replace(" ", "_").replace("+", "plus").replace(",", "")


def run_ablation(
    out: str | Path,
    n: int = 4096,
    seed: int = 0,
    generator: GeneratorConfig | None = None,
    gains: Gains | None = None,
    variants: dict[str, PaperController] | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """One sweep of the same ``n`` scenarios per variant; returns ``[{"label", "controller", "summary"}]``
    and writes them to ``out/results.json``."""
    out = Path(out)
    variants = ablation_variants() if variants is None else variants
    generator = GeneratorConfig() if generator is None else generator
    rows = []
    for k, (label, controller) in enumerate(variants.items()):
        summary = finished_or_run(
            SweepConfig(n=n, seed=seed, generator=generator), out / _folder(label), gains, controller
        )
        log(f"[{k + 1}/{len(variants)}] {label}: success {summary['success_rate']:.4f}")
        rows.append({"label": label, "fixes": controller.fixes(), "summary": summary})
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(rows, indent=1).encode()))
    return rows


def rate_cell(summary: dict, name: str, digits: int = 4) -> str:
    lo, hi = summary[f"{name}_ci95"]
    return f"{summary[f'{name}_rate']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown_table(head: list[str], rows) -> str:
    """A Markdown table of the column titles ``head`` and the rows ``rows`` (lists of cells)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines)


def ablation_table(rows: list[dict]) -> str:
    """A Markdown table of the study: one row per variant."""
    head = [
        "variant",
        *(f"{r.replace('_', ' ')} [95 % CI]" for r in TABLE_RATES),
        "speed ratio",
        "tracking RMSE mean [mm]",
        "max accel ratio p95",
        "accel guard steps",
    ]

    def cells(row):
        s = row["summary"]
        return [
            row["label"],
            *(rate_cell(s, r) for r in TABLE_RATES),
            f"{s['speed_ratio_mean']:.3f}",
            f"{1000 * s['tracking_rmse_mean']:.2f}",
            f"{s['max_accel_ratio_p95']:.2f}",
            f"{100 * s.get('accel_guard_fraction_mean', 0.0):.2f} %",
        ]

    return markdown_table(head, [cells(row) for row in rows])


def run_factorial(
    out: str | Path,
    n: int = 1024,
    seed: int = 0,
    fills: tuple[float, ...] = (0.25, 0.5, 1.0),
    aggressiveness: tuple[float, ...] = (0.2, 0.5, 0.8),
    gains: Gains | None = None,
    base: GeneratorConfig | None = None,
    forms: dict | None = None,
) -> dict[str, list[dict]]:
    """The obstacle density x aggressiveness factorial for each of ``forms`` (label -> controller;
    default :func:`paper_forms`, the 2006 form and the default controller): ``{label: rows}``
    (rows as :func:`~jaxmobman.eval.sweep.factorial_sweep`)."""
    factors = {"obstacle_fill": list(fills), "aggressiveness": list(aggressiveness)}
    forms = paper_forms() if forms is None else forms
    result = {}
    for label, controller in forms.items():
        result[label] = factorial_sweep(
            factors, n, Path(out) / _folder(label), seed=seed, base=base, gains=gains, controller=controller
        )
    return result


#: Operators and obstacle fields well beyond the generator's defaults (12 slots filled at 0.8, a 4 m
#: field free within 1 m, aggressiveness 0.5, full stick 0.5 m/s).
HARD_GENERATORS = {
    "dense, aggressive, fast stick": GeneratorConfig(
        n_obstacles=24, obstacle_fill=1.0, extent=3.0, free_radius=0.7, aggressiveness=1.0, max_speed=1.0
    ),
    "corridor, aggressive": GeneratorConfig(layout="corridor", n_obstacles=24, obstacle_fill=1.0, aggressiveness=1.0),
    "clusters, dense, aggressive": GeneratorConfig(
        layout="clusters", n_obstacles=24, obstacle_fill=1.0, extent=2.5, free_radius=0.6, aggressiveness=1.0
    ),
}


def run_hard(
    out: str | Path,
    n: int = 1024,
    seed: int = 0,
    gains: Gains | None = None,
    forms: dict | None = None,
    horizon: int | None = None,
) -> dict[str, dict]:
    """Each of ``forms`` (default :func:`paper_forms`) on each of :data:`HARD_GENERATORS` (with
    ``horizon`` steps instead of theirs when given): ``{field: {label: summary}}``."""
    forms = paper_forms() if forms is None else forms
    result = {}
    for name, generator in HARD_GENERATORS.items():
        if horizon is not None:
            generator = dataclasses.replace(generator, horizon=horizon)
        result[name] = {}
        for label, controller in forms.items():
            cell = Path(out) / _folder(f"{name} {label}")
            result[name][label] = finished_or_run(
                SweepConfig(n=n, seed=seed, generator=generator), cell, gains, controller
            )
    return result


def hard_table(result: dict[str, dict]) -> str:
    """A Markdown table of :func:`run_hard`: one row per field and form."""
    rates = ("success", "collision", "joint_limit_violation", "tracking_failure", "accel_violation")
    head = ["scenarios", "form", *(r.replace("_", " ") for r in rates), "speed ratio", "max accel ratio p95"]
    rows = [
        [
            name,
            label,
            *(rate_cell(s, r, 3) for r in rates),
            f"{s['speed_ratio_mean']:.3f}",
            f"{s['max_accel_ratio_p95']:.2f}",
        ]
        for name, forms in result.items()
        for label, s in forms.items()
    ]
    return markdown_table(head, rows)


def factorial_table(result: dict[str, list[dict]], rates: tuple[str, ...] = ("success", "collision")) -> str:
    """A Markdown table of :func:`run_factorial`: one row per cell, the forms side by side."""
    labels = list(result)
    head = ["obstacle fill", "aggressiveness"] + [f"{r} ({label})" for r in rates for label in labels]
    rows = [
        [f"{cells[0]['obstacle_fill']}", f"{cells[0]['aggressiveness']}"]
        + [rate_cell(cell["summary"], r, 3) for r in rates for cell in cells]
        for cells in zip(*(result[label] for label in labels))
    ]
    return markdown_table(head, rows)


#: What ``jaxmobman study ablation`` does (its ``--help``).
COMMAND = """Ablation of the controller's fixes on the same scenarios, and the density x aggressiveness factorial.

    jaxmobman study ablation --out runs/ablation            # 4096 scenarios, 18 variants, ~6 min
    jaxmobman study ablation --out runs/ablation --n 512     # a quick look

A thin wrapper of :mod:`jaxmobman.studies.ablation`: the 2006 form, each fix alone, every fix and every fix
but one, each a sweep of the same ``--n`` scenarios (seed ``--seed``); then the obstacle density x
aggressiveness factorial for the 2006 form and the default (``--factorial-n`` scenarios a cell), and
both on operators and fields well beyond the generator's defaults (``--hard-n`` scenarios each,
:data:`jaxmobman.studies.ablation.HARD_GENERATORS`; ``hard.md``).
Writes ``results.json``, ``table.md``, ``factorial.json``, ``factorial.md``, ``ablation.png`` and
``factorial_<form>.png``. An interrupted run resumes where it stopped.
"""


def main(argv: list[str] | None = None, prog: str = "jaxmobman study ablation") -> int:
    """The command line of this study (``jaxmobman study ablation``, ``python -m jaxmobman.studies.ablation``,
    ``python experiments/ablation.py``): :data:`COMMAND` says what it does."""
    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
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

        write_record(args.record, {"n": args.n, "seed": args.seed, "rows": rows}, prog, argv)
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
    sys.exit(main(prog="python -m jaxmobman.studies.ablation"))
