"""The `jaxmobman` subcommands: sweep, tune, bench, teleop, reproduce."""

from __future__ import annotations

import json
import sys

from jaxmobman.runtime.argtypes import MAX_CHUNK_SETPOINT_BYTES, check_output_file, check_writable


def tune_command(parser, args) -> int:
    from jaxmobman.plants import capabilities, make_plant
    from jaxmobman.tune.loss import LossConfig
    from jaxmobman.tune.problem import GRADIENT_METHODS, NOT_DIFFERENTIABLE, Problem, all_parameters
    from jaxmobman.tune.runner import TuneConfig, held_out, tune

    base = _load_gains(parser, args.gains)

    if args.method in GRADIENT_METHODS and capabilities(args.tier).gradient_mode is None:
        parser.error(
            f"--method {args.method} with --tier {args.tier}: the {args.tier} tier is not differentiable; "
            f"{NOT_DIFFERENTIABLE}"
        )
    loss = LossConfig(w_saturation=args.w_saturation)  # checked by its argparse type
    problem = Problem(exact=_make_controller(parser, args), plant=make_plant(args.tier), loss=loss)
    names = tuple(p.strip() for p in args.parameters.split(",") if p.strip())
    if names == ("all",):
        names = all_parameters(problem)
    try:
        config = TuneConfig(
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
    out = check_writable(parser, args.out)
    print(
        f"jaxmobman tune: {config.method}, controller {_controller_text(args)}, tier {args.tier}, "
        f"{config.iterations} iterations, "
        f"minibatches of {config.batch_size} "
        f"from {config.n_train} training scenarios, {config.n_val} validation, {args.n_test} held-out -> {out}"
    )
    try:
        history = tune(config, out, base=base, problem=problem, progress=not args.no_progress, resume=args.resume)
    except ValueError as exc:
        parser.error(str(exc))
    best = history["best"]
    print(
        f"best validation loss {best['val_loss']:.4g} at iteration {best['iteration']} "
        f"({history['rollouts']:,} training rollouts, {history['skipped_steps']} skipped steps)"
    )
    try:
        results = held_out(config, out, base=base, problem=problem, n_test=args.n_test)
    except ValueError as exc:
        parser.error(str(exc))
    from jaxmobman.eval.metrics import format_summary

    print("held-out, tuned gains:")
    print(format_summary(results["tuned"]))
    print(
        f"held-out success rate: defaults {results['defaults']['success_rate']:.4f}, "
        f"tuned {results['tuned']['success_rate']:.4f}; loss {results['defaults']['loss']:.4g} -> "
        f"{results['tuned']['loss']:.4g}"
    )
    print(f"wrote {out / 'gains.json'}, {out / 'history.json'}, {out / 'summary.json'}")
    return 0


def bench_command(parser, args) -> int:
    check_output_file(parser, "--out", args.out, "bench.json")
    from jaxmobman.apps.bench import throughput

    argv = ["--out", args.out, "--n", str(args.n), "--horizon", str(args.horizon), "--repeats", str(args.repeats)]
    return throughput.main(argv + (["--quick"] if args.quick else []))


def _load_gains(parser, path):
    from jaxmobman.model.gains import Gains

    if path is None:
        return Gains()
    try:
        return Gains.load(path)
    except ValueError as exc:
        parser.error(f"--gains: {exc}")


def controller_flags(sub) -> None:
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


def sweep_command(parser, args) -> int:
    from jaxmobman.eval.stats import format_rate
    from jaxmobman.sim.scenario import GeneratorConfig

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
        from jaxmobman.eval.sweep import file_digest

        digest = file_digest(args.scenarios)
    else:
        from jaxmobman.eval.sweep import DEFAULT_N

        n = args.n or DEFAULT_N
    out = check_writable(parser, args.out)
    if args.save_scenarios:
        check_output_file(parser, "--save-scenarios", args.save_scenarios, "scenarios.npz")

    from jaxmobman.eval.sweep import SweepConfig, format_summary, run_sweep
    from jaxmobman.sim.batching import default_chunk_size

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

        from jaxmobman.sim.scenario import random_scenarios, save_scenarios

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
    from jaxmobman.sim.scenario import ScenarioError, load_scenarios

    try:
        return load_scenarios(path, max_n=max_n)
    except ScenarioError as exc:
        parser.error(f"{flag}: {exc}")


LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


def teleop_token(parser, args) -> str | None:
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


def teleop_command(parser, args) -> int:
    gains = _load_gains(parser, args.gains)
    scenario = None if args.scenario is None else _load_scenario_file(parser, "--scenario", args.scenario, max_n=1)
    check_writable(parser, args.record_dir)
    token = teleop_token(parser, args)
    if args.host not in LOOPBACK_HOSTS and token is None:
        print(
            f"teleop: listening on {args.host} with no token: anyone who can reach it can drive the robot",
            file=sys.stderr,
        )
    from jaxmobman.apps.teleop.origin import OriginPolicy
    from jaxmobman.apps.teleop.server import TeleopServer, serve
    from jaxmobman.model.robot import Robot
    from jaxmobman.plants import make_plant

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


def reproduce_command(parser, args) -> int:
    out = check_writable(parser, args.out)
    gains = _load_gains(parser, args.gains)
    from jaxmobman.studies.reproduce import reproduce

    report = reproduce(out, gains, controller=_make_controller(parser, args))
    print(json.dumps(report, indent=2))
    return 0
