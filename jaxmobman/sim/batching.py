"""Batches of scenarios in chunks: padding, compiled programs per device, threads."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.runtime import programs
from jaxmobman.sim.scenario import Scenario

#: Scenarios per chunk when none is given, by JAX backend: on CPU a chunk a few hundred scenarios
#: wide keeps each kernel's working set in cache and a chunk of whole trajectories (``map_chunks``
#: of a rollout) small; an accelerator needs thousands of scenarios per device to be kept busy
#: (the chunk is split over the devices, and results do not depend on it).
DEFAULT_CHUNK = {"cpu": 256}
#: Scenarios per chunk of a kinematic-tier sweep on CPU. A sweep streams its metrics (it keeps a
#: block of rows, not the trajectories: :func:`jaxmobman.eval.metrics.rollout_metrics`), so its memory
#: does not grow with the horizon, and 1024 ran fastest at every horizon measured (the
#: *Performance* guide).
CPU_SWEEP_CHUNK = 1024
#: Scenarios per device of a chunk on an accelerator (GPU, TPU).
ACCELERATOR_CHUNK_PER_DEVICE = 8192


def default_chunk_size(n: int | None = None, tier: str = "kinematic", plant=None) -> int:
    """The chunk size a sweep of ``n`` scenarios on ``plant`` (default: the plant of ``tier``) uses
    when none is given: on CPU, :data:`CPU_SWEEP_CHUNK` for a plant with ``wide_cpu_chunks`` (the
    kinematic one) and :data:`DEFAULT_CHUNK` for the others (MJX was no faster in wider chunks); on
    an accelerator :data:`ACCELERATOR_CHUNK_PER_DEVICE` per device. Never more than the ``n``
    scenarios of the sweep (rounded up to the devices), which would only be padding."""
    from jaxmobman.plants import capabilities

    caps = plant.capabilities if plant is not None else capabilities(tier)
    backend = jax.default_backend()
    if backend == "cpu" and caps.wide_cpu_chunks:
        size = CPU_SWEEP_CHUNK
    elif backend in DEFAULT_CHUNK:
        size = DEFAULT_CHUNK[backend]
    else:
        size = ACCELERATOR_CHUNK_PER_DEVICE * jax.local_device_count()
    return size if n is None else min(size, round_chunk(n))


def plant_chunking(plant, chunk_size: int) -> tuple[int, list | None]:
    """``(chunk size, devices)`` a plant runs with (its :class:`~jaxmobman.plants.Capabilities`): the
    size rounded to the devices used and capped at ``max_batch_per_device`` per device, and a plant
    with host callbacks on one JAX device. ``devices`` None means every local device."""
    caps = plant.capabilities
    size = round_chunk(chunk_size)
    if caps.max_batch_per_device is not None:
        size = min(size, caps.max_batch_per_device * jax.local_device_count())
    return size, (jax.local_devices()[:1] if caps.host_callback else None)


def iter_chunks(n: int, chunk_size: int) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of each chunk of ``range(n)``."""
    for start in range(0, n, chunk_size):
        yield start, min(start + chunk_size, n)


def pad_batch(tree: Any, size: int) -> Any:
    """Pad every leaf's leading axis to ``size`` by repeating its last row (results are dropped)."""

    def pad(x):
        x = jnp.asarray(x)
        missing = size - x.shape[0]
        if missing <= 0:
            return x
        return jnp.concatenate([x, jnp.repeat(x[-1:], missing, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def chunk_runner(
    fn: Callable,
    chunk_size: int,
    devices: list | None = None,
    program: tuple | None = None,
    example: tuple | None = None,
) -> Callable:
    """Jit ``vmap(fn)`` for batches of exactly ``chunk_size`` scenarios, split over the local devices.

    ``fn(scenario, *shared) -> pytree`` is a single-scenario function; the returned
    ``run(chunk, *shared)`` maps it over the chunk with the ``shared`` arguments (gains, say)
    the same for every scenario, so new values of them do not recompile. The chunk size is
    rounded up to a multiple of the device count. With D devices the chunk is cut into D equal
    slices and each device runs the *same* compiled program on its own slice; the calls are
    asynchronous, so the devices (one per core on CPU) work at once. Results come back as host
    NumPy arrays.

    Running one program per slice, rather than one SPMD program over the whole chunk, is what
    makes the results bitwise independent of the device count: a scenario meets the same machine
    code in every configuration (an SPMD-partitioned program is compiled differently and differs
    in the last bit now and then, which a closed loop can amplify). Every chunk has the same
    shape, so it compiles once per device, on a thread per device. ``devices`` restricts the run
    to some devices (the C MuJoCo tier uses one: its physics threads take the cores). ``run``
    also takes a chunk already cut: a list of its slices in device order, each on its device (a
    random sweep draws them so, each device its own slice).

    ``program = (name, static, out_tree)`` keeps the traced program in the program cache
    (:func:`jaxmobman.runtime.program_cache.load_or_export`): ``static`` is everything ``fn`` depends on
    besides its arguments, ``out_tree`` the structure of its result. ``example = (slice, *shared)``
    (arrays or ``jax.ShapeDtypeStruct``, one device's slice) starts the compilation (or the loading
    from the caches) at once, in the background, so it overlaps whatever the caller does before
    the first chunk (a sweep draws its first scenarios meanwhile).
    """
    devices = jax.local_devices() if devices is None else list(devices)
    compiling: list = []  # one future of a compiled program per device, once started

    def start(example: tuple) -> None:
        batched = vmap_chunk(fn, len(example) - 1)
        if program is not None:
            from jaxmobman.runtime import program_cache

            name, static, out_tree = program
            batched = program_cache.load_or_export(name, static, batched, example, out_tree)

        compiling.extend(compile_on_devices(batched, example, devices))

    if example is not None:
        start(example)

    def run(chunk: Scenario | list[Scenario], *shared):
        if isinstance(chunk, list):  # already cut: one slice on each device, in device order
            if len(chunk) != len(devices):
                raise ValueError(f"{len(chunk)} slices of a chunk: expected one per device ({len(devices)})")
            slices = chunk
        elif len(devices) == 1:
            slices = [chunk]
        else:
            n = chunk.batch_size
            if n % len(devices):
                raise ValueError(f"chunk of {n} scenarios: expected a multiple of the {len(devices)} devices")
            step = n // len(devices)
            slices = [jax.device_put(chunk[i * step : (i + 1) * step], d) for i, d in enumerate(devices)]
        # Every slice is placed before any device starts computing: a slice queued on device 0
        # behind its own computation would hold the other devices back.
        pieces = [(piece, *jax.device_put(shared, d)) for piece, d in zip(slices, devices)]
        if not compiling:
            start(pieces[0])
        parts = [future.result()(*args) for future, args in zip(compiling, pieces)]
        if len(parts) == 1:
            return jax.tree_util.tree_map(np.asarray, parts[0])
        return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *parts)

    return run


#: Programs compiled ahead of time in this process, by (program, device, argument shapes), the
#: most recently used last: a runner made again for the same work (each validation of a tuning run)
#: does not read the compilation cache again.
_COMPILED: dict = {}
_COMPILED_KEPT = 64
_COMPILED_LOCK = threading.Lock()
programs.register("jaxmobman.sim.batching.compile_for", _COMPILED.clear, lambda: len(_COMPILED))


def compile_for(fn: Callable, example: tuple, device) -> Any:
    """The jitted ``fn`` compiled (or loaded from the caches) for arguments shaped as ``example``
    (arrays or ``jax.ShapeDtypeStruct``) on ``device``; remembered for the rest of the process.
    The compiled program takes arguments placed on ``device``."""
    leaves, tree = jax.tree.flatten(example)
    known = (fn, device, tree, tuple((np.shape(x), np.dtype(x.dtype)) for x in leaves))
    with _COMPILED_LOCK:
        compiled = _COMPILED.pop(known, None)  # re-inserted below: the most recent last
    if compiled is None:
        sharding = jax.sharding.SingleDeviceSharding(device)
        specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding), example)
        compiled = fn.lower(*specs).compile()
    with _COMPILED_LOCK:
        _COMPILED[known] = compiled
        while len(_COMPILED) > _COMPILED_KEPT:
            del _COMPILED[next(iter(_COMPILED))]
    return compiled


def compile_on_devices(fn: Callable, example: tuple, devices: list) -> list[Future]:
    """Futures of :func:`compile_for` on each of ``devices``, each on a thread of its own: the
    compilations (or the loads from the caches) of the devices run at once, in the background."""
    pool = ThreadPoolExecutor(len(devices))
    futures = [pool.submit(compile_for, fn, example, d) for d in devices]
    pool.shutdown(wait=False)
    return futures


@programs.kept(maxsize=32)
def vmap_chunk(fn: Callable, n_shared: int = 0) -> Callable:
    """``jit(vmap(fn))`` over the first argument, one per function object, so repeated calls
    reuse the compiled program."""
    return jax.jit(jax.vmap(fn, in_axes=(0,) + (None,) * n_shared))


def map_chunks(
    fn: Callable,
    scenarios: Scenario,
    chunk_size: int = 256,
    on_chunk: Callable | None = None,
    shared: tuple = (),
    devices: list | None = None,
    program: tuple | None = None,
) -> Any:
    """Apply the single-scenario ``fn`` to every scenario of a batch, ``chunk_size`` at a time.

    ``fn(scenario, *shared)``: the ``shared`` arguments (robot, gains, ...) are the same for every
    scenario and traced, so new values of them reuse the compiled program.
    Results are gathered to host NumPy arrays; the last chunk is padded and trimmed, so the result
    of scenario i does not depend on the chunk size or the device count.
    ``on_chunk(start, stop, result)`` is called after each chunk (progress, checkpoints).
    ``devices``, ``program``: as in :func:`chunk_runner`.
    """
    n = scenarios.batch_size
    size = round_chunk(chunk_size)
    run = chunk_runner(fn, size, devices, program)
    parts = []
    for start, stop in iter_chunks(n, size):
        chunk = pad_batch(scenarios[start:stop], size)
        result = trim(run(chunk, *shared), stop - start)
        parts.append(result)
        if on_chunk is not None:
            on_chunk(start, stop, result)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *parts)


def trim(tree: Any, n: int) -> Any:
    """Host NumPy copy of the first ``n`` rows of every leaf (drops a chunk's padding)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], tree)


def round_chunk(chunk_size: int) -> int:
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size = {chunk_size!r}: expected an integer >= 1")
    devices = jax.local_device_count()
    return -(-chunk_size // devices) * devices
