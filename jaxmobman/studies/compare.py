"""The testbed's comparison: every controller on the same robot, operators and obstacle fields.

Each controller runs a sweep of the same scenarios (same seed, same generator: scenario i is
drawn from ``fold_in(key, i)`` whatever the controller), so rates are paired. On top of the
sweeps' summaries:

- :func:`comparison_table`: rates with 95 % Wilson intervals, tracking, speed ratio,
  acceleration figures, infeasible QP steps and the sweep's throughput;
- :func:`paired_tracking`: tracking RMSE over the scenarios every controller succeeds on (the
  fair comparison of tracking, since failures have large errors);
- :func:`typical_failures` and :func:`failure_gallery`: each controller's most common failure mode
  and a scenario that shows it, replayed;
- the density x aggressiveness factorial and the hard fields of :mod:`jaxmobman.studies.ablation`, with
  the controllers as forms (:func:`run_factorial`, :func:`run_hard`).

``experiments/compare_controllers.py`` and ``notebooks/controller_comparison.ipynb`` call these.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxmobman.controllers import Controller, make_controller
from jaxmobman.eval.sweep import SweepConfig, finished_or_run, load_sweep, scenarios_at
from jaxmobman.model.robot import Robot
from jaxmobman.runtime.files import atomic_write
from jaxmobman.sim.scenario import GeneratorConfig
from jaxmobman.studies import ablation

#: The controllers compared by default: the paper's 2006 form and fixed form, the whole-body QP,
#: and the paper's command certified by the QP.
COMPARED = ("paper-2006", "paper", "qp", "paper-qp")

#: The failure modes of a scenario, in the order a tie is broken.
FAILURES = ("collision", "joint_limit_violation", "actuator_limit_violation", "tracking_failure")


def controllers(names: tuple[str, ...] = COMPARED) -> dict[str, Controller]:
    """``{name: controller}`` for registry names (:data:`jaxmobman.CONTROLLERS`)."""
    return {name: make_controller(name) for name in names}


def run_comparison(
    out: str | Path,
    n: int = 4096,
    seed: int = 0,
    forms: dict[str, Controller] | None = None,
    generator: GeneratorConfig | None = None,
    tier: str = "kinematic",
    log: Callable[[str], None] = print,
) -> list[dict]:
    """One sweep of the same ``n`` scenarios per controller, in ``out/<name>`` (resumed or read when
    finished); returns ``[{"label", "summary"}]`` and writes ``out/results.json``."""
    out = Path(out)
    forms = controllers() if forms is None else forms
    generator = GeneratorConfig() if generator is None else generator
    rows = []
    for k, (label, controller) in enumerate(forms.items()):
        config = SweepConfig(n=n, seed=seed, generator=generator, tier=tier)
        summary = finished_or_run(config, out / label, controller=controller)
        log(f"[{k + 1}/{len(forms)}] {label} ({tier}): success {summary['success_rate']:.4f}")
        rows.append({"label": label, "summary": summary})
    atomic_write(out / "results.json", lambda f: f.write(json.dumps(rows, indent=1).encode()))
    return rows


#: The rates of the comparison table.
TABLE_RATES = (
    "success",
    "collision",
    "joint_limit_violation",
    "actuator_limit_violation",
    "accel_violation",
    "tracking_failure",
)


def comparison_table(rows: list[dict], paired: dict[str, float] | None = None) -> str:
    """A Markdown table: one row per controller (``rows`` as :func:`run_comparison` returns them);
    ``paired`` adds the tracking RMSE over the scenarios every controller succeeds on."""
    head = [
        "controller",
        *(f"{r.replace('_', ' ')} [95 % CI]" for r in TABLE_RATES),
        "tracking RMSE mean / p95 [mm]",
        *(["tracking RMSE, all succeed [mm]"] if paired else []),
        "speed ratio",
        "max accel ratio p95",
        "min clearance [m]",
        "infeasible steps",
        "sweep [M steps/s]",
    ]

    def cells(row):
        s = row["summary"]
        return [
            row["label"],
            *(ablation.rate_cell(s, r) for r in TABLE_RATES),
            f"{1000 * s['tracking_rmse_mean']:.3f} / {1000 * s['tracking_rmse_p95']:.3f}",
            *([f"{1000 * paired[row['label']]:.3f}"] if paired else []),
            f"{s['speed_ratio_mean']:.3f}",
            f"{s['max_accel_ratio_p95']:.3f}",
            f"{s['min_clearance_min']:.3f}",
            f"{100 * s.get('infeasible_fraction_mean', 0.0):.3f} %",
            f"{s['env_steps_per_s'] / 1e6:.2f}",
        ]

    return ablation.markdown_table(head, [cells(row) for row in rows])


def paired_tracking(out: str | Path, labels: list[str]) -> tuple[dict[str, float], int]:
    """Mean tracking RMSE [m] of each controller over the scenarios on which every controller of
    ``labels`` succeeds (their sweeps in ``out/<label>``), and how many scenarios that is."""
    metrics = {label: load_sweep(Path(out) / label)[1] for label in labels}
    both = np.logical_and.reduce([np.asarray(m["success"], bool) for m in metrics.values()])
    count = int(both.sum())
    rmse = {
        label: float(np.mean(np.asarray(m["tracking_rmse"])[both])) if count else float("nan")
        for label, m in metrics.items()
    }
    return rmse, count


def typical_failures(out: str | Path, labels: list[str]) -> dict[str, dict]:
    """For each controller: its most common failure mode and the failed scenario with that mode
    whose margin is the median among them (a typical case, not the worst): ``{label: {"mode",
    "count", "scenario"}}``, mode None when nothing failed."""
    result = {}
    for label in labels:
        _, m = load_sweep(Path(out) / label)
        counts = {mode: int(np.sum(m[mode])) for mode in FAILURES}
        mode = max(FAILURES, key=lambda k: (counts[k], -FAILURES.index(k)))
        if counts[mode] == 0:
            result[label] = {"mode": None, "count": 0, "scenario": None}
            continue
        failed = np.flatnonzero(np.asarray(m[mode], bool))
        severity = {
            "collision": -np.asarray(m["min_clearance"]),
            "joint_limit_violation": np.asarray(m["max_joint_excess"]),
            "actuator_limit_violation": np.asarray(m["max_abs_u_ratio"]),
            "tracking_failure": np.asarray(m["tracking_max"]),
        }[mode][failed]
        typical = int(failed[np.argsort(severity)[len(failed) // 2]])
        result[label] = {"mode": mode, "count": counts[mode], "scenario": typical}
    return result


def failure_gallery(
    out: str | Path,
    forms: dict[str, Controller],
    seed: int = 0,
    generator: GeneratorConfig | None = None,
    robot: Robot | None = None,
    path: str | Path | None = None,
):
    """Each controller's typical failure (:func:`typical_failures`) replayed with that controller,
    as planar views side by side; a controller that never failed shows the scenario that another
    one failed on. Returns the figure."""
    import jax

    from jaxmobman.model.gains import Gains
    from jaxmobman.plants import KinematicPlant
    from jaxmobman.sim.rollout import batch_rollout
    from jaxmobman.viz import plots

    robot = Robot() if robot is None else robot
    generator = GeneratorConfig() if generator is None else generator
    failures = typical_failures(out, list(forms))
    fallback = next((f["scenario"] for f in failures.values() if f["scenario"] is not None), 0)
    trajs, titles, scenes = [], [], []
    for label, controller in forms.items():
        f = failures[label]
        index = f["scenario"] if f["scenario"] is not None else fallback
        sc = scenarios_at(seed, [index], generator, robot)
        sc = jax.tree_util.tree_map(jax.numpy.asarray, sc)
        trajs.append(batch_rollout(KinematicPlant(), controller, robot, Gains(), sc))
        scenes.append(sc)
        what = f["mode"].replace("_", " ") if f["mode"] else "no failure"
        titles.append(f"{label}: {what} ({f['count']}), scenario {index}")
    stack = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *trajs)
    scenes = jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *scenes)
    return plots.scenario_gallery_figure(stack, scenes, robot=robot, titles=titles, columns=2, path=path)


def run_factorial(out: str | Path, n: int = 1024, seed: int = 0, forms: dict[str, Controller] | None = None, **kw):
    """:func:`jaxmobman.studies.ablation.run_factorial` with the compared controllers as forms."""
    return ablation.run_factorial(out, n=n, seed=seed, forms=controllers() if forms is None else forms, **kw)


def run_hard(out: str | Path, n: int = 1024, seed: int = 0, forms: dict[str, Controller] | None = None, **kw):
    """:func:`jaxmobman.studies.ablation.run_hard` with the compared controllers as forms."""
    return ablation.run_hard(out, n=n, seed=seed, forms=controllers() if forms is None else forms, **kw)


#: What ``jaxmobman study compare_controllers`` does (its ``--help``).
COMMAND = """The controller comparison: the paper's scheme (2006 form and fixed), the whole-body QP and the
paper's command certified by the QP, on the same robot, operators and obstacle fields.

    jaxmobman study compare_controllers --out runs/compare              # the full study
    jaxmobman study compare_controllers --out runs/compare --n 512 --factorial-n 0 --hard-n 0 --mujoco-n 0

A thin wrapper of :mod:`jaxmobman.studies.compare`. For every controller of ``--controllers``: a sweep of the
same ``--n`` random scenarios (seed ``--seed``); the obstacle density x aggressiveness factorial
(``--factorial-n`` a cell); the hard fields of :data:`jaxmobman.studies.ablation.HARD_GENERATORS`
(``--hard-n`` each); ``--mujoco-n`` scenarios on the C MuJoCo tier; the tracking RMSE over the
scenarios every controller succeeds on; each controller's typical failure replayed (gallery.png).
Writes ``table.md``, ``results.json``, ``comparison.png``, ``gallery.png``, ``factorial.md``,
``hard.md``, ``mujoco.md`` and their JSON. An interrupted run resumes where it stopped.
"""


def main(argv: list[str] | None = None, prog: str = "jaxmobman study compare_controllers") -> int:
    """The command line of this study (``jaxmobman study compare_controllers``, ``python -m jaxmobman.studies.compare``,
    ``python experiments/compare_controllers.py``): :data:`COMMAND` says what it does."""

    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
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
        write_record(args.record, {**data, "paired_n": count}, prog, argv)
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
    sys.exit(main(prog="python -m jaxmobman.studies.compare"))
