"""The ``jaxmobman`` command: ``sweep`` (batched evaluation) and ``reproduce`` (paper figures)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}: expected an integer >= 1") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} = {value}: expected an integer >= 1")
        return value

    return parse


def _check_writable(parser: argparse.ArgumentParser, out: str) -> Path:
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        parser.error(f"--out {out}: cannot write there ({exc.strerror or exc})")
    return path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxmobman",
        description="Differentiable batch simulator of a wheeled mobile manipulator under the reactive "
        "controller of Padois, Fourquet & Chiron (2006).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sw = sub.add_parser(
        "sweep",
        help="batched evaluation sweep over random (or recorded) scenarios",
        description="Run N scenarios closed loop and write DIR/summary.json and DIR/metrics.npz.",
    )
    sw.add_argument(
        "--n",
        type=_positive_int("--n"),
        default=None,
        help="number of scenarios (default 4096, or every scenario of --scenarios)",
    )
    sw.add_argument("--seed", type=int, default=0, help="random seed of the scenario stream (default 0)")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--scenarios", default=None, help="scenario file (.npz) to run instead of random ones")
    sw.add_argument("--gains", default=None, help="gains.json (as written by `jaxmobman tune`)")
    sw.add_argument(
        "--tier",
        default="kinematic",
        choices=["kinematic", "mjx", "mujoco"],
        help="plant: kinematic (default), mjx or mujoco",
    )
    sw.add_argument(
        "--horizon",
        type=_positive_int("--horizon"),
        default=2000,
        help="control steps per random scenario (default 2000 = 20 s at 100 Hz)",
    )
    sw.add_argument(
        "--chunk-size",
        type=_positive_int("--chunk-size"),
        default=256,
        help="scenarios per compiled batch (default 256; memory grows with it)",
    )
    sw.add_argument("--obstacles", type=int, default=12, help="obstacle slots per random field (default 12)")
    sw.add_argument(
        "--layout",
        default="uniform",
        choices=["uniform", "clusters", "corridor"],
        help="random obstacle layout (default uniform)",
    )
    sw.add_argument("--aggressiveness", type=float, default=0.5, help="operator aggressiveness in [0, 1]")
    sw.add_argument("--save-scenarios", default=None, help="also write the scenarios run to this .npz file")
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")

    rp = sub.add_parser(
        "reproduce",
        help="the paper's teleoperation figures (Figs. 4 and 5)",
        description="Run the scripted mission and write speed_setpoint.png, planar_view.png, "
        "constraints.png and trajectory.npz.",
    )
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument("--gains", default=None, help="gains.json to use instead of the defaults")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "sweep":
        return _sweep(parser, args)
    return _reproduce(parser, args)


def _load_gains(parser, path):
    from jaxmobman.control import Gains

    if path is None:
        return Gains()
    try:
        return Gains.load(path)
    except ValueError as exc:
        parser.error(f"--gains: {exc}")


def _sweep(parser, args) -> int:
    from jaxmobman.scenario import GeneratorConfig, ScenarioError, load_scenarios

    try:
        generator = GeneratorConfig(
            horizon=args.horizon, n_obstacles=args.obstacles, layout=args.layout, aggressiveness=args.aggressiveness
        )
    except ValueError as exc:
        parser.error(str(exc))
    gains = _load_gains(parser, args.gains)
    if args.tier != "kinematic":
        parser.error(
            f"--tier {args.tier}: the MuJoCo dynamics tiers are not available in this version; use --tier kinematic"
        )
    scenarios = None
    digest = None
    if args.scenarios is not None:
        try:
            scenarios = load_scenarios(args.scenarios)
        except ScenarioError as exc:
            parser.error(f"--scenarios: {exc}")
        available = scenarios.batch_size
        if args.n is not None and args.n > available:
            parser.error(f"--n {args.n}: the scenario file {args.scenarios} holds only {available} scenarios")
        n = args.n or available
        from jaxmobman.sweep import file_digest

        digest = file_digest(args.scenarios)
    else:
        n = args.n or 4096
    out = _check_writable(parser, args.out)
    if args.save_scenarios:
        _check_writable(parser, str(Path(args.save_scenarios).parent))

    from jaxmobman.sweep import SweepConfig, format_summary, run_sweep

    config = SweepConfig(
        n=n,
        seed=args.seed,
        tier=args.tier,
        chunk_size=args.chunk_size,
        generator=generator,
        scenarios_file=args.scenarios,
        scenarios_digest=digest,
    )
    print(
        f"jaxmobman sweep: {n} scenarios x {scenarios.horizon if scenarios else generator.horizon} steps, "
        f"tier {args.tier}, seed {args.seed}, chunks of {args.chunk_size} -> {out}"
    )
    try:
        summary = run_sweep(
            config, out, gains=gains, scenarios=scenarios, resume=args.resume, progress=not args.no_progress
        )
    except ValueError as exc:
        parser.error(str(exc))
    if args.save_scenarios:
        import jax

        from jaxmobman.scenario import random_scenarios, save_scenarios

        sc = scenarios[:n] if scenarios is not None else random_scenarios(jax.random.key(args.seed), n, generator)
        save_scenarios(args.save_scenarios, sc)
    print(format_summary(summary))
    print(
        f"{summary['env_steps']:,} control steps; {summary['env_steps_per_s'] / 1e6:.2f} M steps/s "
        f"({summary['wall_s']:.1f} s, first chunk with compilation {summary['compile_s']:.1f} s)"
    )
    print(f"wrote {out / 'summary.json'} and {out / 'metrics.npz'}")
    return 0


def _reproduce(parser, args) -> int:
    out = _check_writable(parser, args.out)
    gains = _load_gains(parser, args.gains)
    from jaxmobman.reproduce import reproduce

    report = reproduce(out, gains)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
