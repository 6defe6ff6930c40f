"""Closed-loop rollouts: controller and plant stepped together by ``lax.scan``.

The plant is an argument, so the kinematic plant and the physical (MuJoCo) plants are swapped
without touching the controller. Every function here is written for one scenario; batches come
from ``jax.vmap`` (:func:`batch_rollout`) and from :func:`map_chunks`, which runs any
per-scenario function over a large batch in fixed-size chunks (bounded memory), sharding each
chunk's scenario axis across the available JAX devices.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxmobman.control import Gains
from jaxmobman.plants import check_robot
from jaxmobman.robot import Robot
from jaxmobman.scenario import Scenario

if TYPE_CHECKING:
    from jaxmobman.controllers import Controller


class Trajectory(NamedTuple):
    """A closed-loop run, one row per control step (T rows; q and xi are measured at the step's start)."""

    q: jax.Array  # (T, 7) configuration
    xi: jax.Array  # (T, 2) [m] end-effector position
    xi_ref: jax.Array  # (T, 2) [m] filtered position set-point xi*_f
    xi_dot_raw: jax.Array  # (T, 2) [m/s] operator's set-point xi_dot*
    xi_dot_f: jax.Array  # (T, 2) [m/s] filtered set-point xi_dot*_f
    u_cmd: jax.Array  # (T, 4) command sent to the actuators
    u_applied: jax.Array  # (T, 4) inputs realised by the plant at the end of the step
    u_ratio_raw: jax.Array  # (T,) max_i |u_i|/u_max_i before the last guard
    accel_ratio_raw: jax.Array  # (T,) max_i |u_i - u_prev_i|/(u_dot_max_i dt) before the acceleration guard
    alpha: jax.Array  # (T,) redundancy scaling
    active: jax.Array  # (T,) int32 active constraint
    beta: jax.Array  # (T,) transition progress
    potential: jax.Array  # (T,) blended potential P(t)
    potentials: jax.Array  # (T, C) each constraint's potential
    indicators: jax.Array  # (T, C) each constraint's indicator, in the order of the controller's constraints
    clearance: jax.Array  # (T,) [m] smallest platform clearance to an obstacle (whatever the constraints)
    k_f: jax.Array  # (T,) set-point filter gain
    saturated: jax.Array  # (T,) bool, an actuator hit its torque limit during the step
    infeasible: jax.Array  # (T,) bool, the controller could not meet all its constraints (QP controllers)


def init_carry(plant, controller, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int):
    """The closed loop's state at rest in configuration ``q0`` (7,): ``(controller state, plant
    state, measured terms)``, as :func:`closed_loop_step` takes it."""
    plant_state = plant.init(robot, q0)
    ctrl_state = controller.init(robot, gains, q0, n_obstacles)
    # The controller's measured terms of q (the trigonometric terms, for the paper's) are computed
    # once, at the end of the step that produced q, and carried over (see PaperController.step).
    return ctrl_state, plant_state, controller.measure(robot, q0)


def closed_loop_step(
    plant, controller, robot: Robot, gains: Gains, obstacles, obstacle_mask, dt: float, carry, xi_dot_cmd
) -> tuple[Any, Trajectory]:
    """One control period: the controller reads q, the plant holds its command for ``dt``.

    ``carry`` as from :func:`init_carry`; returns the next carry and the period's
    :class:`Trajectory` row. :func:`rollout` scans this step; the live teleoperation loop calls it
    once per period, so a recorded session replays to the same trajectory.
    """
    ctrl_state, plant_state, measured = carry
    q = plant_state.q
    ctrl_state, out = controller.step(robot, gains, ctrl_state, q, xi_dot_cmd, obstacles, obstacle_mask, dt, measured)
    plant_state, pout = plant.step(robot, plant_state, out.u, dt)
    row = Trajectory(
        q=q,
        xi=out.xi,
        xi_ref=out.xi_ref,
        xi_dot_raw=xi_dot_cmd,
        xi_dot_f=out.xi_dot_f,
        u_cmd=out.u,
        u_applied=pout.u_applied,
        u_ratio_raw=out.u_ratio_raw,
        accel_ratio_raw=out.accel_ratio_raw,
        alpha=out.alpha,
        active=out.active,
        beta=out.beta,
        potential=out.potential,
        potentials=out.potentials,
        indicators=out.indicators,
        clearance=out.clearance,
        k_f=out.k_f,
        saturated=pout.saturated,
        infeasible=out.infeasible,
    )
    return (ctrl_state, plant_state, controller.measure(robot, plant_state.q)), row


def _rollout(plant, controller, robot: Robot, gains: Gains, scenario: Scenario, checkpoint: bool = False) -> Trajectory:
    carry = init_carry(plant, controller, robot, gains, scenario.q0, scenario.obstacles.shape[0])

    def body(carry, xi_dot_cmd):
        return closed_loop_step(
            plant, controller, robot, gains, scenario.obstacles, scenario.obstacle_mask, scenario.dt, carry, xi_dot_cmd
        )

    if checkpoint:  # reverse mode stores only each step's carry and recomputes the step
        body = jax.checkpoint(body)
    _, traj = jax.lax.scan(body, carry, scenario.joystick)
    return traj


@functools.partial(jax.jit, static_argnums=(0, 1))
def _rollout_jit(plant, controller, robot: Robot, gains: Gains, scenario: Scenario) -> Trajectory:
    return _rollout(plant, controller, robot, gains, scenario)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _batch_rollout_jit(plant, controller, robot: Robot, gains: Gains, scenarios: Scenario) -> Trajectory:
    return jax.vmap(lambda sc: _rollout(plant, controller, robot, gains, sc))(scenarios)


def rollout(plant, controller: Controller, robot: Robot, gains: Gains, scenario: Scenario) -> Trajectory:
    """Run one scenario closed loop and return its :class:`Trajectory` (jitted).

    Args:
      plant: a :class:`~jaxmobman.plants.Plant` (static, hashable), e.g.
        :class:`~jaxmobman.plants.KinematicPlant`; a physical plant must model ``robot``
        (:func:`~jaxmobman.plants.check_robot`, ValueError otherwise).
      controller: a :class:`~jaxmobman.controllers.Controller` (static), e.g.
        :class:`~jaxmobman.controllers.paper.PaperController`.
      robot, gains: traced parameters; gradients flow into them.
      scenario: one scenario (no batch axis).
    """
    check_robot(plant, robot)
    return _rollout_jit(plant, controller, robot, gains, scenario)


def batch_rollout(plant, controller: Controller, robot: Robot, gains: Gains, scenarios: Scenario) -> Trajectory:
    """:func:`rollout` vmapped over a batch of scenarios (leading axis N); same robot and gains."""
    check_robot(plant, robot)
    return _batch_rollout_jit(plant, controller, robot, gains, scenarios)


# --------------------------------------------------------------------------------------------------
# Chunked, sharded batches
# --------------------------------------------------------------------------------------------------


def scenario_sharding() -> NamedSharding | None:
    """A sharding of the leading (scenario) axis over every local JAX device, or None for one device.

    On CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` makes two devices of the two
    cores; on a GPU host each GPU is a device. Across several hosts, call
    ``jax.distributed.initialize()`` first on each: ``jax.devices()`` then lists every host's
    devices, and the same mesh spans them (each host feeding the scenarios of its own devices).
    """
    devices = jax.devices()
    if len(devices) == 1:
        return None
    mesh = jax.sharding.Mesh(np.asarray(devices), ("scenario",))
    return NamedSharding(mesh, PartitionSpec("scenario"))


#: Scenarios per chunk when none is given, by JAX backend: on CPU a chunk a few hundred scenarios
#: wide keeps each kernel's working set in cache and a chunk of whole trajectories (``map_chunks``
#: of a rollout) small; an accelerator needs thousands of scenarios per device to be kept busy
#: (the chunk is split over the devices, and results do not depend on it).
DEFAULT_CHUNK = {"cpu": 256}
#: Scenarios per chunk of a kinematic-tier sweep on CPU. A sweep streams its metrics (it keeps a
#: block of rows, not the trajectories: :func:`jaxmobman.metrics.rollout_metrics`), so its memory
#: does not grow with the horizon, and 1024 ran fastest at every horizon measured (README,
#: performance section).
CPU_SWEEP_CHUNK = 1024
#: Scenarios per device of a chunk on an accelerator (GPU, TPU).
ACCELERATOR_CHUNK_PER_DEVICE = 8192


def default_chunk_size(n: int | None = None, tier: str = "kinematic") -> int:
    """The chunk size a sweep of ``n`` scenarios on ``tier`` uses when none is given: on CPU,
    :data:`CPU_SWEEP_CHUNK` for the kinematic tier and :data:`DEFAULT_CHUNK` for the dynamics
    tiers (MJX was no faster in wider chunks); on an accelerator
    :data:`ACCELERATOR_CHUNK_PER_DEVICE` per device. Never more than the ``n`` scenarios of the
    sweep (rounded up to the devices), which would only be padding."""
    backend = jax.default_backend()
    if backend == "cpu" and tier == "kinematic":
        size = CPU_SWEEP_CHUNK
    elif backend in DEFAULT_CHUNK:
        size = DEFAULT_CHUNK[backend]
    else:
        size = ACCELERATOR_CHUNK_PER_DEVICE * jax.local_device_count()
    return size if n is None else min(size, _round_chunk(n))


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
    (:func:`jaxmobman.program_cache.load_or_export`): ``static`` is everything ``fn`` depends on
    besides its arguments, ``out_tree`` the structure of its result. ``example = (slice, *shared)``
    (arrays or ``jax.ShapeDtypeStruct``, one device's slice) starts the compilation (or the loading
    from the caches) at once, in the background, so it overlaps whatever the caller does before
    the first chunk (a sweep draws its first scenarios meanwhile).
    """
    devices = jax.local_devices() if devices is None else list(devices)
    compiling: list = []  # one future of a compiled program per device, once started

    def start(example: tuple) -> None:
        batched = _batched(fn, len(example) - 1)
        if program is not None:
            from jaxmobman import program_cache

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


@functools.lru_cache(maxsize=32)
def _batched(fn: Callable, n_shared: int = 0) -> Callable:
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
    size = _round_chunk(chunk_size)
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


def _round_chunk(chunk_size: int) -> int:
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size = {chunk_size!r}: expected an integer >= 1")
    devices = jax.local_device_count()
    return -(-chunk_size // devices) * devices
