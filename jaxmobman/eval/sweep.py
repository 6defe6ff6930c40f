"""Batched evaluation sweeps: many scenarios, chunked, checkpointed, resumable.

A sweep runs the single-scenario function ``metrics(rollout(scenario))`` over N scenarios in
chunks of fixed size (:func:`jaxmobman.sim.batching.map_chunks` machinery). Each finished chunk is
written to ``DIR/chunks/`` atomically, so an interrupted sweep resumed with ``resume=True``
recomputes only the missing chunks; the final ``metrics.npz`` and ``summary.json`` are written
atomically once every chunk is there. Scenario i depends only on ``(seed, i)`` (or on row i of
a scenario file), so the results do not depend on the chunk size or the device count.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import numpy as np

from jaxmobman.controllers import Controller, check_controller, constraint_names, controller_record
from jaxmobman.controllers.paper import PaperController
from jaxmobman.eval.metrics import Metrics, format_summary, rollout_metrics, summarize
from jaxmobman.eval.stats import format_rate
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.plants import make_plant
from jaxmobman.runtime import folder_lock, programs
from jaxmobman.runtime.files import atomic_write, set_aside_earlier
from jaxmobman.runtime.safe_files import npz_bytes, parse_npz, read_bounded, read_json, read_npz
from jaxmobman.sim.batching import chunk_runner, iter_chunks, pad_batch, plant_chunking, round_chunk, trim
from jaxmobman.sim.scenario import GeneratorConfig, Scenario, draw_program, key_parts, random_scenarios


@dataclass
class SweepConfig:
    """Everything that determines a sweep's results (its hash names a resumable run)."""

    n: int
    seed: int = 0
    tier: str = "kinematic"
    chunk_size: int = 256
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    scenarios_file: str | None = None
    scenarios_digest: str | None = None

    def __post_init__(self):
        # Scenario indices are int32 in the generator's program; a JAX key takes a 64-bit seed.
        checks = {
            "n": (self.n, 1, 2**31 - 1),
            "seed": (self.seed, -(2**63), 2**63 - 1),
            "chunk_size": (self.chunk_size, 1, 2**31 - 1),
        }
        for name, (value, least, most) in checks.items():
            if not (isinstance(value, int | np.integer) and not isinstance(value, bool) and least <= value <= most):
                raise ValueError(f"SweepConfig.{name} = {value!r}: expected an integer in [{least}, {most}]")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["generator"] = asdict(self.generator)
        return d


#: The lock a whole sweep holds on its ``--out`` (parts hold ``.sweep-part-I-of-P.lock``).
LOCK_NAME = ".sweep.lock"
#: Scenarios of a random sweep when none is given (``jaxmobman sweep`` without ``--n``).
DEFAULT_N = 4096


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def file_digest(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


@programs.kept(maxsize=16)
def sweep_function(plant, controller, dt: float) -> Callable[[Scenario, Robot, Gains], Metrics]:
    """``(scenario, robot, gains) -> Metrics``, one function object per (plant, controller, dt), so
    every sweep with them reuses one compiled program whatever the robot and gains."""

    def fn(scenario: Scenario, robot: Robot, gains: Gains) -> Metrics:
        return rollout_metrics(plant, controller, robot, gains, scenario)

    return fn


def run_sweep(
    config: SweepConfig,
    out: str | Path,
    gains: Gains | None = None,
    robot: Robot | None = None,
    scenarios: Scenario | None = None,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    part: tuple[int, int] = (0, 1),
    controller: Controller | None = None,
    collective: bool = False,
) -> dict | None:
    """Run (or resume) a sweep, writing ``out/summary.json`` and ``out/metrics.npz``.

    Args:
      config: what to run. Without ``scenarios`` they are drawn from ``config.seed`` and
        ``config.generator``, chunk by chunk (scenario i from ``fold_in(key, i)``).
      out: output folder (created).
      gains, robot: defaults when None.
      controller: any :class:`~jaxmobman.controllers.Controller` (default ``PaperController()``,
        every fix on); recorded in ``summary.json`` as ``controller`` (its name, class, options
        and constraints).
      scenarios: a batch to run instead of drawing (e.g. loaded from a file), N >= config.n.
      resume: keep the finished chunks of an interrupted run with the same configuration.
      part: ``(index, count)``: run only chunks ``index, index + count, ...`` (one part per host
        or per process sharing ``out``, e.g. ``(jax.process_index(), jax.process_count())``).
        Parts keep each other's chunks; the part that finds every chunk present writes the
        results, and ``DIR/chunks/`` is then left in place for the others.
      collective: the parts are the processes of one ``jax.distributed`` job (``part`` is
        ``(jax.process_index(), jax.process_count())``): the chunks' metrics are gathered over
        JAX's collectives (:mod:`jaxmobman.runtime.distributed`), process 0 writes the results, and no
        folder is shared.
    Returns:
      The summary dictionary (also written to ``summary.json``), or None for a part that
      finished before the others.
    """
    index, count = part
    if not (isinstance(count, int) and count >= 1 and isinstance(index, int) and 0 <= index < count):
        raise ValueError(f"part = {part!r}: expected (index, count) with 0 <= index < count")
    out = Path(out)
    lock = out / (LOCK_NAME if count == 1 else f".sweep-part-{index}-of-{count}.lock")
    with folder_lock.hold(lock, {"part": f"{index}/{count}"}, log=log):
        # A whole sweep and the parts of one do not share a folder at once either.
        others = [(p, h) for p, h in folder_lock.live_locks(out, ".sweep*.lock") if p != lock]
        if others:
            path, holder = others[0]
            raise folder_lock.FolderLockError(
                f"{out}: another sweep is writing here ({folder_lock.describe(holder)}, lock {path.name}); "
                "parts of one sweep share a folder, a whole sweep has it alone"
            )
        return _run_sweep(config, out, gains, robot, scenarios, resume, progress, log, part, controller, collective)


def _run_sweep(config, out, gains, robot, scenarios, resume, progress, log, part, controller, collective=False):
    index, count = part
    gains = Gains() if gains is None else gains
    robot = Robot() if robot is None else robot
    plant = make_plant(config.tier, robot)
    controller = PaperController() if controller is None else controller
    check_controller(controller)
    size, devices = plant_chunking(plant, config.chunk_size)
    if size < round_chunk(config.chunk_size):
        cap = plant.capabilities.max_batch_per_device
        log(f"tier {config.tier}: chunks of {size} scenarios ({cap} per device at most)")
    manifest = {
        "config": config.to_dict(),
        "gains": gains.to_dict(),
        "robot": robot.to_dict(),
        "controller": controller_record(controller),
    }
    run_id = _digest(manifest)
    chunks_dir = out / "chunks"
    manifest_path = chunks_dir / "manifest.json"
    _check_outputs(out)
    finished = _finished_run(out)
    if resume and not chunks_dir.exists() and finished is not None:
        if finished == run_id:
            log(f"{out}: this sweep is already complete (run {run_id}); nothing to resume")
            return load_sweep(out)[0]
        raise ValueError(
            f"--resume: {out} holds the finished results of a sweep with another configuration (run {finished}, "
            f"this one {run_id}); rerun without --resume to start over (they are then kept in {out / 'earlier'})"
        )
    if chunks_dir.exists():
        previous = _chunks_run(manifest_path, log)
        if not resume and count == 1:
            if previous == run_id:
                held = len(list(chunks_dir.glob("chunk_*.npz")))
                if held:
                    log(f"{out}: discarding {held} chunks of an interrupted run of this sweep (--resume keeps them)")
                shutil.rmtree(chunks_dir)
            else:
                set_aside_earlier(out, ("chunks",), log, label=f"run-{previous or 'unknown'}")
        elif previous not in (run_id, None):
            raise ValueError(
                f"--resume: {chunks_dir} holds an interrupted sweep with a different configuration "
                f"(run {previous}, this one {run_id}); rerun without --resume to start over "
                f"(its chunks are then kept in {out / 'earlier'})"
            )
    if not resume and count == 1 and finished is not None:
        if finished == run_id:
            log(f"{out}: replacing the earlier results of this same sweep (run {run_id}: the same scenarios and gains)")
        else:
            set_aside_earlier(out, SWEEP_OUTPUTS, log, label=f"run-{finished}")
    chunks_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(manifest_path, lambda f: f.write(json.dumps({"run_id": run_id, **manifest}, indent=1).encode()))

    dt = scenarios.dt if scenarios is not None else config.generator.dt
    horizon = scenarios.horizon if scenarios is not None else config.generator.horizon
    # The traced chunk program is kept in the program cache (not the C MuJoCo tier's: host callbacks).
    metrics_tree = jax.tree.structure(Metrics(*([0] * len(Metrics._fields))))
    program = None if plant.capabilities.host_callback else ("sweep", (plant, controller, dt), metrics_tree)
    per = size // (len(devices) if devices else jax.local_device_count())  # scenarios per device
    if scenarios is None:
        draw, one_slice = _slice_drawer(config, robot, per, devices or jax.local_devices())
    else:
        draw = None
        one_slice = jax.tree.map(lambda x: jax.ShapeDtypeStruct((per, *np.shape(x)[1:]), x.dtype), scenarios)
    # The chunk program compiles (or loads) in the background while the first scenarios are drawn.
    run = chunk_runner(
        sweep_function(plant, controller, dt), size, devices, program=program, example=(one_slice, robot, gains)
    )
    spans = list(iter_chunks(config.n, size))
    collective = collective and count > 1
    if collective and len(spans) < count:
        raise ValueError(
            f"{len(spans)} chunks of {size} for {count} processes: every process needs one (a smaller --chunk-size)"
        )
    mine = spans[index::count]
    done = verified_chunks(chunks_dir, mine, run_id, log)
    todo = [(a, b) for a, b in mine if (a, b) not in done]
    if len(todo) < len(mine):
        log(f"resuming: {len(mine) - len(todo)} of {len(mine)} chunks already done")

    bar = _progress(len(mine), len(mine) - len(todo), progress)
    t0 = time.perf_counter()
    steps_done = 0
    compile_s = None
    t_steady, steps_steady = None, 0  # throughput after the first chunk (which includes compilation)
    for start, stop in todo:
        t_chunk = time.perf_counter()
        chunk = pad_batch(scenarios[start:stop], size) if draw is None else draw(start)
        result = trim(run(chunk, robot, gains), stop - start)
        now = time.perf_counter()
        if compile_s is None:
            compile_s = now - t_chunk
            t_steady = now
        else:
            steps_steady += (stop - start) * horizon
        write_chunk(chunks_dir, start, stop, {**result._asdict(), "run_id": np.asarray(run_id)})
        steps_done += (stop - start) * horizon
        if bar is not None:
            rate = steps_steady / (now - t_steady) if steps_steady else steps_done / (now - t0)
            bar.set_postfix_str(format_rate(rate))
            bar.update(1)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    if steps_steady:
        rate = steps_steady / (time.perf_counter() - t_steady)
    else:
        rate = steps_done / wall if steps_done else 0.0

    if collective:
        from jaxmobman.runtime import distributed

        held = verified_chunks(chunks_dir, mine, run_id, log)
        _refuse_missing(chunks_dir, [s for s in mine if s not in held])
        every = distributed.gather_chunks(spans, index, count, held, size)  # every process waits here
        shutil.rmtree(chunks_dir, ignore_errors=True)
        if index != 0:
            log(f"process {index} of {count}: {len(mine)} chunks done, gathered by process 0, which writes the results")
            return None
        parts = [every[s] for s in spans]
    else:
        present = verified_chunks(chunks_dir, spans, run_id, log)
        missing = [s for s in spans if s not in present]
        if missing and count > 1:
            log(f"part {index}/{count} done; {len(missing)} of {len(spans)} chunks still to come from the other parts")
            return None
        _refuse_missing(chunks_dir, missing)
        parts = [present[s] for s in spans]
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in Metrics._fields}
    summary = summarize(metrics, constraint_names(controller))
    summary.update(
        run_id=run_id,
        seed=config.seed,
        tier=config.tier,
        controller=controller_record(controller),
        horizon=horizon,
        dt=dt,
        chunk_size=size,
        gains=gains.to_dict(),
        env_steps=config.n * horizon,
        env_steps_this_run=steps_done,
        wall_s=wall,
        compile_s=compile_s if compile_s is not None else 0.0,
        env_steps_per_s=rate,
        steady=bool(steps_steady),  # rate measured after the first chunk (else over the whole run)
        scenarios_file=config.scenarios_file,
        generator=asdict(config.generator),
        devices=len(devices) if devices else jax.local_device_count(),
        processes=count if collective else 1,
        version=_version(),
    )
    # metrics.npz first, summary.json last: the summary commits the pair, and both carry the run id
    # (load_sweep refuses a pair from two runs, as a kill between the two renames would leave).
    arrays = {"scenario": np.arange(config.n), "run_id": np.asarray(run_id), **metrics}
    atomic_write(out / "metrics.npz", lambda f: f.write(npz_bytes(arrays)))
    atomic_write(out / "summary.json", lambda f: f.write(json.dumps(summary, indent=2).encode()))
    if count == 1:
        shutil.rmtree(chunks_dir)
    return summary


def _slice_drawer(config: SweepConfig, robot: Robot, per: int, devices: list) -> tuple[Callable, Scenario]:
    """``(draw, shapes)``: ``draw(start)`` gives the random scenarios ``start ..`` of the sweep's
    stream (those :func:`random_scenarios` gives) as one slice of ``per`` per device, each drawn on
    its device by the generator's program (kept in the program cache): no copy between devices;
    ``shapes`` is one slice's (``jax.ShapeDtypeStruct`` leaves).

    The generator is a program apart from the chunk's, so sweeps of other generator settings (a
    factorial's cells) share one compiled chunk program."""
    from jaxmobman.runtime import program_cache

    data, impl = key_parts(jax.random.key(config.seed))
    program = program_cache.load_or_export(
        "scenarios",
        (config.generator, per, impl),
        draw_program(config.generator, per, impl),
        (data, np.int32(0), robot),
        jax.tree.structure(Scenario(0, 0, 0, 0, dt=config.generator.dt)),
    )
    placed = [jax.device_put((data, robot), d) for d in devices]

    def draw(start: int) -> list[Scenario]:
        return [
            program(key, jax.device_put(np.int32(start + i * per), d), robot_d)
            for i, (d, (key, robot_d)) in enumerate(zip(devices, placed))
        ]

    return draw, jax.eval_shape(program, data, np.int32(0), robot)


#: The most bytes of arrays a chunk or a sweep's metrics.npz may hold when read back.
MAX_RESULT_BYTES = 4 << 30


def _chunk_prefix(start: int, stop: int) -> str:
    return f"chunk_{start:09d}_{stop:09d}"


def write_chunk(chunks_dir: Path, start: int, stop: int, arrays: dict) -> Path:
    """Write a finished chunk atomically as ``chunk_<start>_<stop>.<digest>.npz``, the digest
    (16 hex digits of SHA-256) of the file's own bytes, so a truncated, garbled or edited chunk is
    told from a whole one when it is read back (one file, one rename: no manifest to keep in step
    with it, which parts of a sweep writing into one folder at once would race on)."""
    data = npz_bytes(arrays)
    path = chunks_dir / f"{_chunk_prefix(start, stop)}.{hashlib.sha256(data).hexdigest()[:16]}.npz"
    atomic_write(path, lambda f: f.write(data))
    return path


def _load_chunk(path: Path, run_id: str) -> tuple[dict | None, str | None]:
    """``(metrics, None)`` of the chunk file ``path`` of run ``run_id``, or ``(None, why not)``:
    its bytes read once, checked against the digest in its name, then parsed."""
    parts = path.name.split(".")
    if len(parts) != 3 or len(parts[1]) != 16:
        return None, "no digest in its name (written by an earlier version, or not by jaxmobman)"
    try:
        data = read_bounded(path, MAX_RESULT_BYTES, "a sweep chunk")
        if hashlib.sha256(data).hexdigest()[:16] != parts[1]:
            return None, "its bytes do not match the digest in its name (truncated, garbled or edited)"
        chunk = parse_npz(data, str(path), MAX_RESULT_BYTES, what="a sweep chunk")
    except ValueError as exc:
        return None, str(exc)
    if str(chunk.get("run_id", "")) != run_id:
        return None, f"it belongs to run {str(chunk.get('run_id'))[:40]}, not {run_id}"
    missing = [k for k in Metrics._fields if k not in chunk]
    if missing:
        return None, f"it lacks the metrics {missing}"
    return {k: chunk[k] for k in Metrics._fields}, None


def verified_chunks(chunks_dir: Path, spans: list[tuple[int, int]], run_id: str, log=print) -> dict:
    """``{(start, stop): metrics}`` of the chunks of ``spans`` present in ``chunks_dir`` and whole:
    each file's digest checked against its bytes, its run id against ``run_id``. A bad chunk is
    removed with a warning (``log``), so that it is computed again."""
    good = {}
    for start, stop in spans:
        for path in sorted(chunks_dir.glob(f"{_chunk_prefix(start, stop)}*.npz")):
            metrics, problem = _load_chunk(path, run_id)
            if problem is None and (start, stop) not in good:
                good[(start, stop)] = metrics
                continue
            if problem is not None:
                log(f"warning: {path}: {problem}; computing this chunk again")
                path.unlink(missing_ok=True)
    return good


def _refuse_missing(chunks_dir: Path, missing: list[tuple[int, int]]) -> None:
    """Raise when chunks this process has just written went missing or bad (each bad one was
    named in a warning and removed)."""
    if missing:
        raise ValueError(
            f"{chunks_dir}: the chunks {[_chunk_prefix(*s) for s in missing[:4]]} went missing or bad after they "
            "were written; rerun with --resume to compute them again"
        )


#: The files a finished sweep leaves in its folder (a new run of another configuration keeps an
#: earlier run's in ``earlier/run-<id>/``).
SWEEP_OUTPUTS = ("summary.json", "metrics.npz")


def _check_outputs(out: Path) -> None:
    """Refuse, before any work, a folder whose result paths are not what a sweep writes there."""
    for name, directory in (("summary.json", False), ("metrics.npz", False), ("chunks", True)):
        path = out / name
        if not (path.exists() or path.is_symlink()):
            continue
        if path.is_symlink() or path.is_dir() != directory or not (path.is_dir() or path.is_file()):
            expected = "a folder" if directory else "a regular file"
            raise ValueError(f"{path}: is in the way of the sweep's results (expected {expected} or nothing there)")


def _finished_run(out: Path) -> str | None:
    """The run id of the finished sweep in ``out`` (``"unreadable"`` when its files cannot be read),
    or None when there is none."""
    if not (out / "summary.json").exists():
        return None
    try:
        summary = read_json(out / "summary.json", MAX_SUMMARY_BYTES, "a sweep summary", allow_constants=True)
    except ValueError:
        return "unreadable"
    run = summary.get("run_id") if isinstance(summary, dict) else None
    return run if isinstance(run, str) else "unreadable"


def _chunks_run(manifest_path: Path, log) -> str | None:
    """The run id the chunks' manifest names, or None (with a warning) when it is missing or
    unreadable: each chunk is then judged by the run id it holds."""
    if not manifest_path.exists():
        return None
    try:
        manifest = read_json(manifest_path, MAX_SUMMARY_BYTES, "a sweep's chunk manifest")
        if not (isinstance(manifest, dict) and isinstance(manifest.get("run_id"), str)):
            raise ValueError(f"{manifest_path}: no run_id in it")
    except ValueError as exc:
        log(f"warning: {exc}; each chunk is judged by the run id it holds")
        return None
    return manifest["run_id"]


#: The most bytes of a summary.json or chunk manifest read back.
MAX_SUMMARY_BYTES = 64 << 20


def finished_or_run(
    config: SweepConfig,
    out: str | Path,
    gains: Gains | None = None,
    controller: Controller | None = None,
    progress: bool = False,
) -> dict:
    """The summary of the sweep folder ``out``: read when it holds a finished sweep of ``config.n``
    scenarios, else run (resuming its chunks). Studies made of many sweeps resume cell by cell."""
    summary_path = Path(out) / "summary.json"
    resume = True
    if summary_path.exists() and (Path(out) / "metrics.npz").exists():
        try:
            summary, _ = load_sweep(out)
        except ValueError:
            summary = {}
        if summary.get("n") == config.n:
            return summary
        resume = False  # another configuration's results: the plain run keeps them in earlier/
    return run_sweep(
        config, out, gains=gains, progress=progress, resume=resume, log=lambda s: None, controller=controller
    )


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="chunk", desc="sweep", dynamic_ncols=True)


def _version() -> str:
    from jaxmobman._version import __version__

    return __version__


def load_sweep(path: str | Path) -> tuple[dict, dict]:
    """Read a sweep folder: ``(summary, metrics)`` with metrics as NumPy arrays (one row each)."""
    path = Path(path)
    summary = read_json(path / "summary.json", MAX_SUMMARY_BYTES, "a sweep summary", allow_constants=True)
    if not isinstance(summary, dict):
        raise ValueError(f"{path / 'summary.json'}: expected a JSON object, got {type(summary).__name__}")
    metrics = read_npz(path / "metrics.npz", MAX_RESULT_BYTES, what="a sweep's metrics.npz")
    ids = summary.get("run_id"), str(metrics.pop("run_id", ""))
    if ids[0] is not None and ids[1] and ids[0] != ids[1]:
        raise ValueError(
            f"{path}: summary.json (run {ids[0]}) and metrics.npz (run {ids[1]}) are from different sweeps; "
            "run the sweep again"
        )
    return summary, metrics


def scenarios_at(seed: int, indices, generator: GeneratorConfig | None = None, robot: Robot | None = None) -> Scenario:
    """The random scenarios of a sweep with ``seed`` at the given indices (to replay them)."""
    generator = generator or GeneratorConfig()
    key = jax.random.key(seed)
    parts = [random_scenarios(key, 1, generator, robot, start=int(i)) for i in indices]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)


def factorial_sweep(
    factors: dict[str, list],
    n: int,
    out: str | Path,
    seed: int = 0,
    base: GeneratorConfig | None = None,
    gains: Gains | None = None,
    progress: bool = False,
    controller: Controller | None = None,
) -> list[dict]:
    """One sweep of ``n`` scenarios per combination of generator settings (a full factorial).

    ``factors`` maps :class:`~jaxmobman.sim.scenario.GeneratorConfig` fields to the values to try,
    e.g. ``{"obstacle_fill": [0.25, 0.5, 1.0], "aggressiveness": [0.2, 0.8]}``. Each cell is
    written to ``out/<field>=<value>,...`` (and resumed from there if interrupted). Returns one
    row per cell: the settings and the cell's summary.
    """
    import itertools

    base = base or GeneratorConfig()
    names = list(factors)
    for name in names:
        if name not in {f.name for f in dataclasses.fields(GeneratorConfig)}:
            raise ValueError(f"factorial_sweep: {name!r} is not a GeneratorConfig field")
    rows = []
    for values in itertools.product(*(factors[k] for k in names)):
        settings = dict(zip(names, values))
        generator = dataclasses.replace(base, **settings)
        cell = Path(out) / ",".join(f"{k}={v}" for k, v in settings.items())
        config = SweepConfig(n=n, seed=seed, generator=generator)
        summary = finished_or_run(config, cell, gains=gains, controller=controller, progress=progress)
        rows.append({**settings, "summary": summary})
    return rows


__all__ = [
    "SweepConfig",
    "factorial_sweep",
    "format_summary",
    "load_sweep",
    "run_sweep",
    "scenarios_at",
]
