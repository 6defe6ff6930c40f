"""The ``jaxmobman`` command: ``sweep`` (batched evaluation), ``reproduce`` (paper figures), ``bench``."""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import sys
import tempfile
from pathlib import Path


def _checked(name: str, convert, ok, expected: str):
    """An argparse type: ``convert(text)`` that ``ok`` accepts, the error naming the flag ``name``
    and what was ``expected``."""

    def parse(text: str):
        shown = text if len(text) <= 60 else f"{text[:30]}...({len(text)} characters)"
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {shown!r}: expected {expected}") from None
        if not ok(value):
            shown = str(value) if len(text) <= 60 else shown
            raise argparse.ArgumentTypeError(f"{name} = {shown}: expected {expected}")
        return value

    return parse


def _positive_int(name: str, most: int = 2**31 - 1):
    """An integer in [1, ``most``] (default: what an int32 index holds, as the scenario stream's)."""
    return _checked(name, int, lambda v: 1 <= v <= most, f"an integer in [1, {most}]")


#: Seeds the command line takes: NumPy's legacy generator (which CMA-ES seeds with seed + 1) takes
#: at most 2**32 - 1.
MAX_SEED = 2**32 - 2


def _seed(name: str = "--seed"):
    return _checked(name, int, lambda v: 0 <= v <= MAX_SEED, f"an integer in [0, {MAX_SEED}]")


def _int_in(name: str, least: int, most: int):
    return _checked(name, int, lambda v: least <= v <= most, f"an integer in [{least}, {most}]")


def _non_negative_float(name: str):
    return _checked(name, float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def _int_list(flag: str):
    """An argparse type: comma-separated integers, at least one (their range is checked where they
    are used, e.g. ``tuning_study.check_distinct``)."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} = {text!r}: expected comma-separated integers") from None
        if not values:
            raise argparse.ArgumentTypeError(f"{flag} = {text!r}: expected at least one integer")
        return values

    return parse


def _part(text: str) -> tuple[int, int]:
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--part {text!r}: expected I/P, e.g. 0/4") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"--part {text!r}: expected 0 <= I < P")
    return index, count


def _check_writable(parser: argparse.ArgumentParser, out: str, flag: str = "--out") -> Path:
    """The output folder ``out``, created and checked writable; the root folder, an empty name
    and a file are refused (results would be strewn over a folder that is not the run's)."""
    if not out.strip():
        parser.error(f"{flag} {out!r}: expected a folder name")
    path = Path(out)
    if path.resolve() == Path(path.resolve().anchor):
        parser.error(f"{flag} {out}: the root folder; expected a folder of its own for the results")
    if path.exists() and not path.is_dir():
        parser.error(f"{flag} {out}: is a file; expected a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        parser.error(f"{flag} {out}: cannot write there ({exc.strerror or exc})")
    return path


def _check_output_file(parser: argparse.ArgumentParser, flag: str, name: str, example: str) -> Path:
    """An output file that the command writes at its end, checked before the work: a name, not a
    folder or a device, in a folder that can be written."""
    path = Path(name)
    if not name.strip() or name.endswith(("/", "\\")):
        parser.error(f"{flag} {name!r}: expected a file name")
    if path.is_dir():
        parser.error(f"{flag} {name}: is a folder; expected a file name (e.g. {Path(name) / example})")
    if path.exists() and not path.is_file():
        parser.error(f"{flag} {name}: is not a regular file (a device or a pipe); expected a file name")
    _check_writable(parser, str(path.parent), flag)
    return path


def configure_host_devices(count: int | None = None) -> int | None:
    """Give JAX one CPU device per core (up to 8), so the scenario axis is sharded over every core.

    One XLA CPU device runs on one core. This sets ``jax_num_cpu_devices``, which works only before
    JAX runs its first operation: it does nothing once JAX has started, or when ``XLA_FLAGS``
    already sets ``--xla_force_host_platform_device_count``. ``JAXMOBMAN_HOST_DEVICES`` overrides
    the count (``1`` keeps a single device). Results do not depend on the count. Returns the
    count set, or None.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if count is None:
        env = os.environ.get("JAXMOBMAN_HOST_DEVICES")
        if env is not None:
            try:
                count = int(env)
            except ValueError:
                count = 0
            if count < 1:
                raise SystemExit(f"JAXMOBMAN_HOST_DEVICES = {env!r}: expected an integer >= 1")
        else:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            count = min(cores, 8)
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # JAX has already run something in this process
        return None
    return count


def _configure_compile_cache(parser, args) -> None:
    from jaxmobman import compile_cache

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


def configure_runtime() -> None:
    """What every command sets before JAX starts, for a notebook or a script: one device per core
    (:func:`configure_host_devices`) and the persistent compilation cache
    (:func:`jaxmobman.compile_cache.enable`)."""
    from jaxmobman import compile_cache

    configure_host_devices()
    compile_cache.enable()


#: The longest horizon the command line takes (``scenario.MAX_HORIZON``: 10**6 steps, said here
#: again only so that building the parser imports no JAX; a test checks the two agree).
MAX_HORIZON = 10**6
#: The most bytes of joystick set-points one chunk of random scenarios may take; a long horizon
#: gets a smaller default chunk.
MAX_CHUNK_SETPOINT_BYTES = 1 << 30


def build_parser() -> argparse.ArgumentParser:
    from jaxmobman.plants import TIERS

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
        type=_positive_int("--n"),
        default=None,
        help="number of scenarios (default 4096, or every scenario of --scenarios)",
    )
    sw.add_argument("--seed", type=_seed(), default=0, help="random seed of the scenario stream (default 0)")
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
        type=_positive_int("--horizon", MAX_HORIZON),
        default=2000,
        help="control steps per random scenario (default 2000 = 20 s at 100 Hz)",
    )
    sw.add_argument(
        "--chunk-size",
        type=_positive_int("--chunk-size", 1 << 20),
        default=None,
        help="scenarios per compiled batch (default on CPU: 1024 on the kinematic tier, whatever the horizon, as "
        "a sweep keeps no trajectories; 256 on the dynamics tiers; 8192 per device on a GPU; never more than --n)",
    )
    sw.add_argument(
        "--obstacles", type=_int_in("--obstacles", 0, 1024), default=12, help="obstacle slots per random field (12)"
    )
    sw.add_argument(
        "--layout",
        default="uniform",
        choices=["uniform", "clusters", "corridor"],
        help="random obstacle layout (default uniform)",
    )
    sw.add_argument("--aggressiveness", type=float, default=0.5, help="operator aggressiveness in [0, 1]")
    sw.add_argument(
        "--obstacle-fill",
        type=float,
        default=0.8,
        help="probability in [0, 1] that an obstacle slot holds an obstacle (default 0.8)",
    )
    sw.add_argument(
        "--extent", type=float, default=4.0, help="outer radius [m] of a random field around the start (default 4)"
    )
    sw.add_argument("--save-scenarios", default=None, help="also write the scenarios run to this .npz file")
    sw.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    sw.add_argument(
        "--part",
        type=_part,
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
    dist.add_argument("--num-processes", type=_positive_int("--num-processes"), default=None, help="processes")
    dist.add_argument("--process-id", type=int, default=None, help="this process, 0 to --num-processes - 1")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    _controller_flags(sw)

    rp = sub.add_parser(
        "reproduce",
        parents=[common],
        help="the paper's teleoperation figures (Figs. 4 and 5)",
        description="Run the scripted mission and write speed_setpoint.png, planar_view.png, "
        "constraints.png and trajectory.npz.",
    )
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument("--gains", default=None, help="gains.json to use instead of the defaults")
    _controller_flags(rp)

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
        default="grad",
        choices=["grad", "smoothed", "cmaes", "random"],
        help="optimiser (default grad; smoothed: Adam on a randomised-smoothing gradient of the exact loss)",
    )
    tn.add_argument("--iterations", type=_positive_int("--iterations"), default=200, help="steps (default 200)")
    tn.add_argument("--n-train", type=_positive_int("--n-train"), default=512, help="training scenarios (512)")
    tn.add_argument("--n-val", type=_positive_int("--n-val"), default=256, help="validation scenarios (256)")
    tn.add_argument("--n-test", type=_positive_int("--n-test"), default=2048, help="held-out scenarios (2048)")
    tn.add_argument("--batch-size", type=_positive_int("--batch-size"), default=32, help="minibatch (default 32)")
    tn.add_argument(
        "--horizon", type=_positive_int("--horizon", MAX_HORIZON), default=2000, help="steps per scenario (2000)"
    )
    tn.add_argument("--seed", type=_seed(), default=0, help="seed of the scenario sets and the optimiser (default 0)")
    tn.add_argument(
        "--parameters",
        default="W,K,alpha_max",
        help="comma-separated fields of Gains to tune, or 'all': every continuous gain the controller reads "
        "(default W,K,alpha_max)",
    )
    tn.add_argument("--learning-rate", type=float, default=0.05, help="peak Adam step on log-gains (grad)")
    tn.add_argument("--popsize", type=_positive_int("--popsize"), default=8, help="candidates per generation")
    tn.add_argument(
        "--sigma0", type=float, default=0.3, help="initial CMA-ES step / random-search spread on the log-gains (0.3)"
    )
    tn.add_argument(
        "--w-saturation",
        type=_non_negative_float("--w-saturation"),
        default=0.0,
        help="weight of the torque-saturated fraction of steps in the loss (default 0; 20 with --tier mujoco keeps "
        "CMA-ES from gains that run away there, see the README)",
    )
    tn.add_argument("--validate-every", type=_positive_int("--validate-every"), default=10, help="default 10")
    tn.add_argument(
        "--patience", type=int, default=0, help="validations without improvement before stopping (0: never)"
    )
    tn.add_argument(
        "--backtrack",
        action="store_true",
        help="grad: after a validation worse than the best, go back to the best gains with half the step",
    )
    tn.add_argument(
        "--clip-scenarios",
        type=float,
        default=0.0,
        metavar="Q",
        help="grad: clip each scenario's gradient at the Q-quantile of the minibatch's gradient norms before "
        "averaging (0, the default: the gradient of the mean loss)",
    )
    tn.add_argument(
        "--switch-correction",
        type=float,
        default=0.0,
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
    _controller_flags(tn)

    bn = sub.add_parser(
        "bench",
        parents=[common],
        help="throughput of the batched rollout vs NumPy and a Python loop (jaxmobman/bench/throughput.py)",
        description="Measure jaxmobman's batched rollout, the same controller in vectorised NumPy "
        "(scalar-unrolled and matrix forms) and a per-step Python loop side by side, and the peak "
        "memory of a large sweep; print the ratios and write a JSON record.",
    )
    bn.add_argument("--out", default="runs/bench.json", help="JSON record (default runs/bench.json)")
    bn.add_argument("--n", type=_positive_int("--n"), default=4096, help="scenarios (default 4096)")
    bn.add_argument("--horizon", type=_positive_int("--horizon"), default=2000, help="steps (default 2000)")
    bn.add_argument("--repeats", type=_positive_int("--repeats"), default=3, help="best of (default 3)")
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
    tp.add_argument("--port", type=_port, default=8765, help="TCP port (default 8765)")
    tp.add_argument("--tier", default="kinematic", choices=TIERS, help="plant (default kinematic)")
    tp.add_argument("--scenario", default=None, help="scenario file: initial configuration and obstacles (first row)")
    tp.add_argument("--gains", default=None, help="gains.json (default: the defaults)")
    tp.add_argument("--record-dir", default="runs/teleop", help="where recordings go (default runs/teleop)")
    tp.add_argument("--max-sessions", type=_positive_int("--max-sessions"), default=4, help="robots at once (4)")
    tp.add_argument(
        "--max-recordings", type=_positive_int("--max-recordings"), default=100, help="recordings this run writes (100)"
    )
    tp.add_argument(
        "--max-record-mb", type=_positive_int("--max-record-mb"), default=1024, help="MB of recordings at most (1024)"
    )
    tp.add_argument(
        "--max-frames-per-s",
        type=_positive_int("--max-frames-per-s"),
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
    _controller_flags(tp)
    return parser


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port = {text!r}: expected an integer in [0, 65535]") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"--port = {value}: expected an integer in [0, 65535]")
    return value


#: XLA flag that makes MJX on CPU about 4x faster here (PERF_NOTES; ``jaxmobman bench-dynamics``
#: measures it) and slows the kinematic tier a little, so it is set for ``--tier mjx`` only.
MJX_XLA_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def configure_xla_for_mjx() -> bool:
    """Add :data:`MJX_XLA_FLAG` to ``XLA_FLAGS`` unless it is set already (before JAX starts)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {MJX_XLA_FLAG}".strip()
    return True


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "tier", None) == "mjx":
        configure_xla_for_mjx()
    _configure_compile_cache(parser, args)
    if args.command == "teleop":
        configure_host_devices(1)  # one robot: one device, the other cores serve the page and the physics
        return _teleop(parser, args)
    configure_host_devices()
    if args.command == "sweep":
        args.collective = False
        if args.distributed or any(
            getattr(args, k) is not None for k in ("coordinator", "num_processes", "process_id")
        ):
            if args.part != (0, 1):
                parser.error("--part and the distributed flags: give one of them (a job's processes are its parts)")
            from jaxmobman import distributed

            try:
                args.part = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
            except ValueError as exc:
                parser.error(str(exc))
            args.collective = True
        return _sweep(parser, args)
    if args.command == "bench":
        return _bench(parser, args)
    if args.command == "tune":
        return _tune(parser, args)
    return _reproduce(parser, args)


def _tune(parser, args) -> int:
    from jaxmobman import tuning

    base = _load_gains(parser, args.gains)
    from jaxmobman.plants import make_plant

    if args.method in tuning.GRADIENT_METHODS and args.tier not in tuning.GRADIENT_MODES:
        parser.error(
            f"--method {args.method} with --tier {args.tier}: the {args.tier} tier is not differentiable; "
            f"{tuning.NOT_DIFFERENTIABLE}"
        )
    loss = tuning.LossConfig(w_saturation=args.w_saturation)  # checked by its argparse type
    problem = tuning.Problem(exact=_make_controller(parser, args), plant=make_plant(args.tier), loss=loss)
    names = tuple(p.strip() for p in args.parameters.split(",") if p.strip())
    if names == ("all",):
        names = tuning.all_parameters(problem)
    try:
        config = tuning.TuneConfig(
            method=args.method,
            iterations=args.iterations,
            batch_size=min(args.batch_size, args.n_train),
            n_train=args.n_train,
            n_val=args.n_val,
            horizon=args.horizon,
            seed=args.seed,
            parameters=names,
            learning_rate=args.learning_rate,
            popsize=args.popsize,
            sigma0=args.sigma0,
            validate_every=args.validate_every,
            patience=args.patience,
            backtrack=args.backtrack,
            clip_scenarios=args.clip_scenarios,
            switch_correction=args.switch_correction,
        )
    except ValueError as exc:
        parser.error(str(exc).replace("TuneConfig.", "--").replace("_", "-"))
    out = _check_writable(parser, args.out)
    print(
        f"jaxmobman tune: {config.method}, controller {_controller_text(args)}, tier {args.tier}, "
        f"{config.iterations} iterations, "
        f"minibatches of {config.batch_size} "
        f"from {config.n_train} training scenarios, {config.n_val} validation, {args.n_test} held-out -> {out}"
    )
    try:
        history = tuning.tune(
            config, out, base=base, problem=problem, progress=not args.no_progress, resume=args.resume
        )
    except ValueError as exc:
        parser.error(str(exc))
    best = history["best"]
    print(
        f"best validation loss {best['val_loss']:.4g} at iteration {best['iteration']} "
        f"({history['rollouts']:,} training rollouts, {history['skipped_steps']} skipped steps)"
    )
    try:
        results = tuning.held_out(config, out, base=base, problem=problem, n_test=args.n_test)
    except ValueError as exc:
        parser.error(str(exc))
    from jaxmobman.metrics import format_summary

    print("held-out, tuned gains:")
    print(format_summary(results["tuned"]))
    print(
        f"held-out success rate: defaults {results['defaults']['success_rate']:.4f}, "
        f"tuned {results['tuned']['success_rate']:.4f}; loss {results['defaults']['loss']:.4g} -> "
        f"{results['tuned']['loss']:.4g}"
    )
    print(f"wrote {out / 'gains.json'}, {out / 'history.json'}, {out / 'summary.json'}")
    return 0


def _bench(parser, args) -> int:
    _check_output_file(parser, "--out", args.out, "bench.json")
    from jaxmobman.bench import throughput

    argv = ["--out", args.out, "--n", str(args.n), "--horizon", str(args.horizon), "--repeats", str(args.repeats)]
    return throughput.main(argv + (["--quick"] if args.quick else []))


def _load_gains(parser, path):
    from jaxmobman.control import Gains

    if path is None:
        return Gains()
    try:
        return Gains.load(path)
    except ValueError as exc:
        parser.error(f"--gains: {exc}")


def _controller_flags(sub) -> None:
    from jaxmobman.controllers import CONTROLLERS
    from jaxmobman.controllers.paper import FIXES

    sub.add_argument(
        "--controller",
        default="paper",
        metavar="NAME",
        help=f"one of {', '.join(CONTROLLERS)} (default paper: the paper's scheme with every fix; paper-2006: "
        "every fix off; qp: the whole-body QP; paper-qp: the paper's command certified by the QP), or your own "
        "as module:attribute or file.py:attribute",
    )
    sub.add_argument(
        "--enable",
        action="append",
        default=[],
        choices=FIXES,
        metavar="FIX",
        help=f"turn a fix of the paper's controller on (paper, paper-2006, paper-qp): {', '.join(FIXES)}",
    )
    sub.add_argument("--disable", action="append", default=[], choices=FIXES, metavar="FIX", help="turn a fix off")


def _make_controller(parser, args):
    from jaxmobman.controllers import load_controller, make_controller

    both = sorted(set(args.enable) & set(args.disable))
    if both:
        parser.error(f"--enable and --disable both name {both}")
    options = {**dict.fromkeys(args.enable, True), **dict.fromkeys(args.disable, False)}
    try:
        if options and args.controller == "paper-qp":
            return make_controller("paper-qp", paper=make_controller("paper", **options))
        if options and args.controller not in ("paper", "paper-2006"):
            parser.error(f"--enable/--disable: the fixes belong to the paper's controller, not {args.controller!r}")
        return load_controller(args.controller, **options)
    except ValueError as exc:
        parser.error(f"--controller: {exc}")


def _controller_text(args) -> str:
    return args.controller + "".join(f" +{f}" for f in args.enable) + "".join(f" -{f}" for f in args.disable)


def _sweep(parser, args) -> int:
    from jaxmobman._util import format_rate
    from jaxmobman.scenario import GeneratorConfig

    flags = {  # GeneratorConfig's fields the command line sets, by flag
        "--horizon": "horizon",
        "--obstacles": "n_obstacles",
        "--layout": "layout",
        "--aggressiveness": "aggressiveness",
        "--obstacle-fill": "obstacle_fill",
        "--extent": "extent",
    }
    try:
        generator = GeneratorConfig(
            **{field: getattr(args, flag[2:].replace("-", "_")) for flag, field in flags.items()}
        )
    except ValueError as exc:
        message = str(exc)
        for flag, field in flags.items():
            message = message.replace(f"GeneratorConfig.{field} =", f"{flag} =")
        parser.error(message)
    gains = _load_gains(parser, args.gains)
    controller = _make_controller(parser, args)
    scenarios = None
    digest = None
    if args.scenarios is not None:
        scenarios = _load_scenario_file(parser, "--scenarios", args.scenarios, max_n=args.n)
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
        _check_output_file(parser, "--save-scenarios", args.save_scenarios, "scenarios.npz")

    from jaxmobman.closed_loop import default_chunk_size
    from jaxmobman.sweep import SweepConfig, format_summary, run_sweep

    per_scenario = (scenarios.horizon if scenarios is not None else generator.horizon) * 2 * 4  # float32 set-points
    fits = max(1, MAX_CHUNK_SETPOINT_BYTES // per_scenario)
    if args.chunk_size is None:
        args.chunk_size = min(default_chunk_size(n, args.tier), fits)
    elif args.chunk_size > fits:
        parser.error(
            f"--chunk-size {args.chunk_size}: a chunk's set-points would take "
            f"{args.chunk_size * per_scenario / 2**30:.3g} GiB at this horizon; expected at most {fits} a chunk"
        )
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
        f"tier {args.tier}, controller {_controller_text(args)}"
        + f", seed {args.seed}, chunks of {args.chunk_size} -> {out}"
    )
    try:
        summary = run_sweep(
            config,
            out,
            gains=gains,
            scenarios=scenarios,
            resume=args.resume,
            progress=not args.no_progress,
            part=args.part,
            controller=controller,
            collective=args.collective,
        )
    except ValueError as exc:
        parser.error(str(exc))
    if summary is None:  # a part finished before the others, or a process of a job other than 0
        return 0
    if args.save_scenarios:
        import jax

        from jaxmobman.scenario import random_scenarios, save_scenarios

        sc = scenarios[:n] if scenarios is not None else random_scenarios(jax.random.key(args.seed), n, generator)
        save_scenarios(args.save_scenarios, sc)
    print(format_summary(summary))
    processes = summary.get("processes", 1)
    print(
        f"{summary['env_steps']:,} control steps in {summary['wall_s']:.1f} s on {summary['devices']} device(s)"
        + (f" in each of {processes} processes (process 0's timing)" if processes > 1 else "")
        + "; "
        + f"{format_rate(summary['env_steps_per_s'])} {'after the first chunk' if summary['steady'] else 'overall'}, "
        f"the first chunk taking {summary['compile_s']:.1f} s with compilation"
    )
    print(f"wrote {out / 'summary.json'} and {out / 'metrics.npz'}")
    return 0


def _load_scenario_file(parser, flag: str, path: str, max_n: int | None = None):
    from jaxmobman.scenario import ScenarioError, load_scenarios

    try:
        return load_scenarios(path, max_n=max_n)
    except ScenarioError as exc:
        parser.error(f"{flag}: {exc}")


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def _teleop_token(parser, args) -> str | None:
    """The live server's token: ``--token``, a fresh one when bound beyond loopback, none with
    ``--no-token`` or on loopback."""
    import secrets

    if args.token is not None and args.no_token:
        parser.error("--token and --no-token exclude each other")
    if args.token is not None:
        if len(args.token) < 16:
            parser.error(f"--token: {len(args.token)} characters; expected at least 16")
        return args.token
    if args.no_token or args.host in LOOPBACK_HOSTS:
        return None
    return secrets.token_urlsafe(24)


def _teleop(parser, args) -> int:
    gains = _load_gains(parser, args.gains)
    scenario = None if args.scenario is None else _load_scenario_file(parser, "--scenario", args.scenario, max_n=1)
    _check_writable(parser, args.record_dir)
    token = _teleop_token(parser, args)
    if args.host not in LOOPBACK_HOSTS and token is None:
        print(
            f"teleop: listening on {args.host} with no token: anyone who can reach it can drive the robot",
            file=sys.stderr,
        )
    from jaxmobman.plants import make_plant
    from jaxmobman.robot import Robot
    from jaxmobman.teleop.origin import OriginPolicy
    from jaxmobman.teleop.server import TeleopServer, serve

    try:
        policy = OriginPolicy(args.host, args.allow_origin, args.public_name)
    except ValueError as exc:
        parser.error(str(exc))
    robot = Robot()
    server = TeleopServer(
        make_plant(args.tier, robot),
        tier=args.tier,
        scenario=scenario,
        robot=robot,
        gains=gains,
        record_dir=args.record_dir,
        max_sessions=args.max_sessions,
        origin_policy=policy,
        controller=_make_controller(parser, args),
        max_recordings=args.max_recordings,
        max_record_bytes=args.max_record_mb << 20,
        token=token,
        max_frames_per_s=float(args.max_frames_per_s),
        frame_burst=max(args.max_frames_per_s // 2, 1),
    )
    try:
        serve(server, args.host, args.port)
    except OSError as exc:
        parser.error(f"--host {args.host} --port {args.port}: cannot listen there ({exc.strerror or exc})")
    return 0


def _reproduce(parser, args) -> int:
    out = _check_writable(parser, args.out)
    gains = _load_gains(parser, args.gains)
    from jaxmobman.reproduce import reproduce

    report = reproduce(out, gains, controller=_make_controller(parser, args))
    print(json.dumps(report, indent=2))
    return 0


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
