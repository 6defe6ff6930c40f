"""The `jaxmobman` command: its parser and entry point."""

from __future__ import annotations

import argparse
import atexit
import os
import sys

from jaxmobman.apps.commands import (
    bench_command,
    controller_flags,
    reproduce_command,
    sweep_command,
    teleop_command,
    tune_command,
)
from jaxmobman.runtime.argtypes import MAX_HORIZON, int_in, non_negative_float, part, port, positive_int, seed
from jaxmobman.runtime.devices import configure_host_devices, configure_xla_for_mjx


def _configure_compile_cache(parser, args) -> None:
    from jaxmobman.runtime import compile_cache

    if args.no_compile_cache:
        if args.compile_cache is not None:
            parser.error("--compile-cache and --no-compile-cache: give one of them")
        compile_cache.disable()
        return
    if args.command == "bench" and args.compile_cache is None:
        compile_cache.disable()  # its compile times are compile times, not cache loads
        return
    folder = compile_cache.enable(args.compile_cache)
    if folder is None and args.compile_cache is not None:
        parser.error(f"--compile-cache {args.compile_cache}: cannot write there")


def build_parser() -> argparse.ArgumentParser:
    """The parser; every default a flag shares with a library setting is read from it (the
    generator's from :class:`~jaxmobman.sim.scenario.GeneratorConfig`, the tuning's from
    :class:`~jaxmobman.tune.config.TuneConfig` and :class:`~jaxmobman.tune.loss.LossConfig`)."""
    from jaxmobman.eval.sweep import DEFAULT_N
    from jaxmobman.plants import TIERS
    from jaxmobman.sim.scenario import GeneratorConfig
    from jaxmobman.tune.config import N_TEST, TUNING_METHODS, TuneConfig
    from jaxmobman.tune.loss import LossConfig

    gen, tune, loss = GeneratorConfig(), TuneConfig(), LossConfig()

    parser = argparse.ArgumentParser(
        prog="jaxmobman",
        description="Differentiable batch simulator of a wheeled mobile manipulator under the reactive "
        "controller of Padois, Fourquet & Chiron (2006).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    cache = common.add_argument_group("compilation cache")
    cache.add_argument(
        "--compile-cache",
        metavar="DIR",
        default=None,
        help="keep compiled programs in DIR (default: $JAXMOBMAN_COMPILE_CACHE, else ~/.cache/jaxmobman/xla), so "
        "the next run of the same work skips compilation; bench compiles afresh unless this is given",
    )
    cache.add_argument("--no-compile-cache", action="store_true", help="compile afresh and keep nothing")

    sw = sub.add_parser(
        "sweep",
        parents=[common],
        help="batched evaluation sweep over random (or recorded) scenarios",
        description="Run N scenarios closed loop and write DIR/summary.json and DIR/metrics.npz.",
    )
    sw.add_argument(
        "--n",
        type=positive_int("--n"),
        default=None,
        help=f"number of scenarios (default {DEFAULT_N}, or every scenario of --scenarios)",
    )
    sw.add_argument("--seed", type=seed(), default=0, help="random seed of the scenario stream (default 0)")
    sw.add_argument("--out", required=True, help="output folder")
    sw.add_argument("--scenarios", default=None, help="scenario file (.npz) to run instead of random ones")
    sw.add_argument("--gains", default=None, help="gains.json (as written by `jaxmobman tune`)")
    sw.add_argument(
        "--tier",
        default="kinematic",
        choices=TIERS,
        help="plant: kinematic (default), mjx or mujoco",
    )
    sw.add_argument(
        "--horizon",
        type=positive_int("--horizon", MAX_HORIZON),
        default=gen.horizon,
        help=f"control steps per random scenario (default {gen.horizon} = {gen.horizon * gen.dt:g} s at "
        f"{1 / gen.dt:g} Hz)",
    )
    sw.add_argument(
        "--chunk-size",
        type=positive_int("--chunk-size", 1 << 20),
        default=None,
        help="scenarios per compiled batch (default on CPU: 1024 on the kinematic tier, whatever the horizon, as "
        "a sweep keeps no trajectories; 256 on the dynamics tiers; 8192 per device on a GPU; never more than --n)",
    )
    sw.add_argument(
        "--obstacles",
        type=int_in("--obstacles", 0, 1024),
        default=gen.n_obstacles,
        help=f"obstacle slots per random field ({gen.n_obstacles})",
    )
    sw.add_argument(
        "--layout",
        default=gen.layout,
        choices=["uniform", "clusters", "corridor"],
        help=f"random obstacle layout (default {gen.layout})",
    )
    sw.add_argument(
        "--aggressiveness",
        type=float,
        default=gen.aggressiveness,
        help=f"operator aggressiveness in [0, 1] (default {gen.aggressiveness})",
    )
    sw.add_argument(
        "--obstacle-fill",
        type=float,
        default=gen.obstacle_fill,
        help=f"probability in [0, 1] that an obstacle slot holds an obstacle (default {gen.obstacle_fill})",
    )
    sw.add_argument(
        "--extent",
        type=float,
        default=gen.extent,
        help=f"outer radius [m] of a random field around the start (default {gen.extent:g})",
    )
    sw.add_argument("--save-scenarios", default=None, help="also write the scenarios run to this .npz file")
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    sw.add_argument(
        "--part",
        type=part,
        default=(0, 1),
        metavar="I/P",
        help="run only part I of P (chunks I, I+P, ...) into a shared --out: one part per host; the part "
        "that completes the set writes the results (default 0/1, everything)",
    )
    dist = sw.add_argument_group("several processes or hosts (jax.distributed; no shared file system needed)")
    dist.add_argument(
        "--distributed",
        action="store_true",
        help="join a jax.distributed job whose coordinator, size and rank the cluster environment gives "
        "(SLURM, Open MPI, ...); process 0 writes the results",
    )
    dist.add_argument("--coordinator", metavar="HOST:PORT", default=None, help="the job's coordinator (process 0's)")
    dist.add_argument("--num-processes", type=positive_int("--num-processes"), default=None, help="processes")
    dist.add_argument("--process-id", type=int, default=None, help="this process, 0 to --num-processes - 1")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    controller_flags(sw)

    rp = sub.add_parser(
        "reproduce",
        parents=[common],
        help="the paper's teleoperation figures (Figs. 4 and 5)",
        description="Run the scripted mission and write speed_setpoint.png, planar_view.png, "
        "constraints.png and trajectory.npz.",
    )
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument("--gains", default=None, help="gains.json to use instead of the defaults")
    controller_flags(rp)

    tn = sub.add_parser(
        "tune",
        parents=[common],
        help="tune W, K and alpha_max by gradients through whole rollouts (or CMA-ES / random search)",
        description="Tune the gains on a training set of random scenarios, keep the best on a validation "
        "set, and evaluate them on a held-out set: writes DIR/gains.json and DIR/history.json as it goes, "
        "then DIR/summary.json (held-out, exact metrics, tuned gains) and DIR/summary_defaults.json.",
    )
    tn.add_argument("--out", required=True, help="output folder")
    tn.add_argument(
        "--method",
        default=tune.method,
        choices=TUNING_METHODS,
        help=f"optimiser (default {tune.method}; smoothed: Adam on a randomised-smoothing gradient of the exact loss)",
    )
    for flag, help_text in (
        ("--iterations", "steps"),
        ("--n-train", "training scenarios"),
        ("--n-val", "validation scenarios"),
        ("--batch-size", "minibatch"),
        ("--popsize", "candidates per generation"),
    ):
        default = getattr(tune, flag[2:].replace("-", "_"))
        tn.add_argument(flag, type=positive_int(flag), default=default, help=f"{help_text} (default {default})")
    tn.add_argument("--n-test", type=positive_int("--n-test"), default=N_TEST, help=f"held-out scenarios ({N_TEST})")
    tn.add_argument(
        "--horizon",
        type=positive_int("--horizon", MAX_HORIZON),
        default=tune.horizon,
        help=f"steps per scenario ({tune.horizon})",
    )
    tn.add_argument(
        "--seed", type=seed(), default=tune.seed, help=f"seed of the scenario sets and the optimiser ({tune.seed})"
    )
    parameters = ",".join(tune.parameters)
    tn.add_argument(
        "--parameters",
        default=parameters,
        help="comma-separated fields of Gains to tune, or 'all': every continuous gain the controller reads "
        f"(default {parameters})",
    )
    tn.add_argument(
        "--learning-rate",
        type=float,
        default=tune.learning_rate,
        help=f"peak Adam step on log-gains (grad; default {tune.learning_rate})",
    )
    tn.add_argument(
        "--sigma0",
        type=float,
        default=tune.sigma0,
        help=f"initial CMA-ES step / random-search spread on the log-gains ({tune.sigma0})",
    )
    tn.add_argument(
        "--w-saturation",
        type=non_negative_float("--w-saturation"),
        default=loss.w_saturation,
        help=f"weight of the torque-saturated fraction of steps in the loss (default {loss.w_saturation:g}; 20 "
        "with --tier mujoco keeps "
        "CMA-ES from gains that run away there: the documentation's tuning studies)",
    )
    tn.add_argument(
        "--validate-every",
        type=positive_int("--validate-every"),
        default=tune.validate_every,
        help=f"steps between validations (default {tune.validate_every})",
    )
    tn.add_argument(
        "--patience",
        type=int,
        default=tune.patience,
        help=f"validations without improvement before stopping ({tune.patience}: never)",
    )
    tn.add_argument(
        "--backtrack",
        action="store_true",
        help="grad: after a validation worse than the best, go back to the best gains with half the step",
    )
    tn.add_argument(
        "--clip-scenarios",
        type=float,
        default=tune.clip_scenarios,
        metavar="Q",
        help="grad: clip each scenario's gradient at the Q-quantile of the minibatch's gradient norms before "
        "averaging (0, the default: the gradient of the mean loss)",
    )
    tn.add_argument(
        "--switch-correction",
        type=float,
        default=tune.switch_correction,
        metavar="Q",
        help="grad: add a randomised-smoothing estimate of what the gradient misses at the arbitration's "
        "switches, each scenario's missed slope clipped at the Q-quantile of the minibatch's (1: unclipped); two "
        "more forward rollouts of each scenario a step (0, the default: off)",
    )
    tn.add_argument(
        "--tier",
        default="kinematic",
        choices=TIERS,
        help="plant the rollouts run on (default kinematic); mjx: gradients in forward mode; mujoco (C MuJoCo, "
        "not differentiable): --method cmaes, smoothed or random. Validation and the held-out set use it too",
    )
    tn.add_argument("--gains", default=None, help="gains.json to start from (default: the defaults)")
    tn.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from DIR/checkpoint.npz (without it, an earlier run's files in DIR are "
        "moved to DIR/earlier/)",
    )
    tn.add_argument("--no-progress", action="store_true", help="no progress bar")
    controller_flags(tn)

    bn = sub.add_parser(
        "bench",
        parents=[common],
        help="throughput of the batched rollout vs NumPy and a Python loop (jaxmobman/apps/bench/throughput.py)",
        description="Measure jaxmobman's batched rollout, the same controller in vectorised NumPy "
        "(scalar-unrolled and matrix forms) and a per-step Python loop side by side, and the peak "
        "memory of a large sweep; print the ratios and write a JSON record.",
    )
    bn.add_argument("--out", default="runs/bench.json", help="JSON record (default runs/bench.json)")
    bn.add_argument("--n", type=positive_int("--n"), default=4096, help="scenarios (default 4096)")
    bn.add_argument("--horizon", type=positive_int("--horizon"), default=2000, help="steps (default 2000)")
    bn.add_argument("--repeats", type=positive_int("--repeats"), default=3, help="best of (default 3)")
    bn.add_argument("--quick", action="store_true", help="tiny sizes and no memory sweep (a smoke run)")

    tp = sub.add_parser(
        "teleop",
        parents=[common],
        help="drive the simulated robot live from a joystick in the browser",
        description="Serve a page with a virtual joystick (mouse, touch, arrow keys or a gamepad) and a live "
        "top view; each browser tab drives its own robot at the control period. Record writes the session "
        "as a scenario file that `jaxmobman sweep --scenarios` replays.",
    )
    tp.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    tp.add_argument("--port", type=port, default=8765, help="TCP port (default 8765)")
    tp.add_argument("--tier", default="kinematic", choices=TIERS, help="plant (default kinematic)")
    tp.add_argument("--scenario", default=None, help="scenario file: initial configuration and obstacles (first row)")
    tp.add_argument("--gains", default=None, help="gains.json (default: the defaults)")
    tp.add_argument("--record-dir", default="runs/teleop", help="where recordings go (default runs/teleop)")
    tp.add_argument("--max-sessions", type=positive_int("--max-sessions"), default=4, help="robots at once (4)")
    tp.add_argument(
        "--max-recordings", type=positive_int("--max-recordings"), default=100, help="recordings this run writes (100)"
    )
    tp.add_argument(
        "--max-record-mb", type=positive_int("--max-record-mb"), default=1024, help="MB of recordings at most (1024)"
    )
    tp.add_argument(
        "--max-frames-per-s",
        type=positive_int("--max-frames-per-s"),
        default=100,
        help="frames a connection may send per second (100; the page sends at most 50): beyond, they are dropped "
        "and counted, and a connection that floods is closed",
    )
    tp.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="another web origin (scheme://host[:port]) whose pages may drive the robot; repeatable. By default "
        "only the server's own page, reached through a loopback name or --host, may connect",
    )
    tp.add_argument(
        "--token",
        default=None,
        help="require this token (?token=... in the URL, then a cookie) on every request; by default a fresh "
        "one is made and printed when --host is not a loopback address",
    )
    tp.add_argument("--no-token", action="store_true", help="no token even beyond loopback (not recommended)")
    tp.add_argument(
        "--public-name",
        action="append",
        default=[],
        metavar="NAME",
        help="a host name others reach this machine by (e.g. robot-lab.local), accepted in the Host header; "
        "repeatable. Listening on every address (--host 0.0.0.0), this machine's own addresses and host name "
        "are accepted already",
    )
    controller_flags(tp)
    from jaxmobman.studies import STUDIES

    st = sub.add_parser(
        "study",
        help="run a study (ablation, controller comparison, sim-to-sim, tuning studies)",
        description="Run one of the studies; `jaxmobman study NAME --help` lists its flags.",
    )
    st.add_argument("name", choices=sorted(STUDIES), help="the study")
    st.add_argument("args", nargs=argparse.REMAINDER, help="its flags")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "study":  # each study sets up its own runtime and reads its own flags
        from jaxmobman.studies import run_study

        return run_study(args.name, args.args)
    if getattr(args, "tier", None) == "mjx":
        configure_xla_for_mjx()
    _configure_compile_cache(parser, args)
    if args.command == "teleop":
        configure_host_devices(1)  # one robot: one device, the other cores serve the page and the physics
        return teleop_command(parser, args)
    configure_host_devices()
    if args.command == "sweep":
        args.collective = False
        if args.distributed or any(
            getattr(args, k) is not None for k in ("coordinator", "num_processes", "process_id")
        ):
            if args.part != (0, 1):
                parser.error("--part and the distributed flags: give one of them (a job's processes are its parts)")
            from jaxmobman.runtime import distributed

            try:
                args.part = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
            except ValueError as exc:
                parser.error(str(exc))
            args.collective = True
        return sweep_command(parser, args)
    if args.command == "bench":
        return bench_command(parser, args)
    if args.command == "tune":
        return tune_command(parser, args)
    return reproduce_command(parser, args)


def entry() -> None:
    """The ``jaxmobman`` command: :func:`main`, then a quick exit.

    Once ``main`` returns, the exit handlers run (JAX's own, the temporary folders', logging's),
    the output is flushed, and the process ends with ``os._exit``: it skips the interpreter's
    teardown, in which jaxlib takes about 0.2 s on this machine to shut its runtime down (a
    trivial JAX script spends 0.22 s after its last exit handler). Every result is written and
    closed by then (atomically, in ``main``). An exception or an argument error exits the usual way.
    """
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    entry()
