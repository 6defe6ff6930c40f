"""The sim-to-sim study: the same scenarios on several plant tiers, compared
(:func:`jaxmobman.eval.sim_to_sim.compare_tiers`), with its command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: What ``jaxmobman study sim_to_sim`` does (its ``--help``).
COMMAND = """Sim-to-sim report: the same scenarios and gains on the kinematic tier and the dynamics tiers.

    jaxmobman study sim_to_sim --out runs/sim_to_sim [--n 256] [--tiers kinematic,mujoco,mjx]

A thin wrapper of :func:`jaxmobman.eval.sim_to_sim.compare_tiers`: draws ``--n`` random scenarios of
``--horizon`` steps from ``--seed`` (the sweep's generator), runs them on every tier with the same
gains, and writes ``report.json`` (rates side by side, end-effector deviation, lag, slip, timings)
and ``dynamics_gap.png``.
"""


def main(argv: list[str] | None = None, prog: str = "jaxmobman study sim_to_sim") -> int:
    """The command line of this study (``jaxmobman study sim_to_sim``, ``python -m jaxmobman.studies.sim_to_sim``,
    ``python experiments/sim_to_sim.py``): :data:`COMMAND` says what it does."""
    parser = argparse.ArgumentParser(prog=prog, description=COMMAND.split("\n\n")[0])
    parser.add_argument("--out", default="runs/sim_to_sim")
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tiers", default="kinematic,mujoco,mjx", help="comma-separated; the first is the reference")
    parser.add_argument("--gains", default=None, help="gains.json (default: the default gains)")
    parser.add_argument(
        "--controller", default="paper", help="a name of jaxmobman.CONTROLLERS or module:attribute (default paper)"
    )
    parser.add_argument("--record", default=None, help="also write the report as a stamped record (docs/records/)")
    args = parser.parse_args(argv)
    tiers = tuple(t.strip() for t in args.tiers.split(",") if t.strip())
    known = ("kinematic", "mjx", "mujoco")
    for t in tiers:
        if t not in known:
            parser.error(f"--tiers: {t!r} is not one of {known}")
    if args.n < 1 or args.horizon < 2:
        parser.error(f"--n {args.n} / --horizon {args.horizon}: expected n >= 1 and horizon >= 2")

    from jaxmobman.runtime.devices import configure_runtime, configure_xla_for_mjx

    if "mjx" in tiers:
        configure_xla_for_mjx()
    configure_runtime()
    import jax
    import numpy as np

    from jaxmobman.controllers import controller_record, load_controller
    from jaxmobman.eval.sim_to_sim import compare_tiers, format_report
    from jaxmobman.model.gains import Gains
    from jaxmobman.runtime.files import atomic_write
    from jaxmobman.sim.scenario import GeneratorConfig, random_scenarios
    from jaxmobman.viz.plots import dynamics_gap_figure

    try:
        controller = load_controller(args.controller)
    except ValueError as exc:
        parser.error(f"--controller: {exc}")
    gains = Gains() if args.gains is None else Gains.load(args.gains)
    scenarios = random_scenarios(jax.random.key(args.seed), args.n, GeneratorConfig(horizon=args.horizon))
    report, arrays = compare_tiers(scenarios, tiers, reference=tiers[0], gains=gains, controller=controller)
    report.update(seed=args.seed, gains=gains.to_dict(), controller=controller_record(controller))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "report.json", lambda f: f.write(json.dumps(report, indent=2).encode()))
    if args.record:
        from jaxmobman.runtime.provenance import write_record

        write_record(args.record, {"n": args.n, "horizon": args.horizon, **report}, prog, argv)
    curves = {f"{t}_deviation": arrays[t]["deviation"].astype(np.float32) for t in tiers if "deviation" in arrays[t]}
    atomic_write(out / "deviation.npz", lambda f: np.savez(f, time=arrays["time"], **curves))
    dynamics_gap_figure(report, arrays, scenarios, path=out / "dynamics_gap.png")
    print(format_report(report))
    print(f"wrote {out / 'report.json'}, {out / 'deviation.npz'} and {out / 'dynamics_gap.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m jaxmobman.studies.sim_to_sim"))
