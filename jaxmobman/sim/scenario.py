"""Scenarios: what the operator does and where the obstacles are.

A :class:`Scenario` holds, for one run (or with a leading batch axis, for many):

- ``joystick`` (T, 2) [m/s]: the operator's end-effector velocity set-points, world frame, one
  per control period;
- ``obstacles`` (K, 2) [m]: low point obstacles, world frame; ``obstacle_mask`` (K,) bool marks
  those that exist (fields with fewer than K obstacles);
- ``q0`` (7,): the initial configuration;
- ``dt`` [s]: the control period (static: one per batch, as in the file format).

The generators are keyed and reproducible: the same key gives the same scenario whatever the
batch it is drawn in (each scenario's key is ``jax.random.fold_in(key, index)``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.core.checks import float_dtype
from jaxmobman.core.pytree import pytree_dataclass, static_field
from jaxmobman.model.robot import Robot
from jaxmobman.runtime import programs
from jaxmobman.runtime.files import atomic_write


class ScenarioError(ValueError):
    """A scenario (file or arrays) that cannot be run; the message names the array and index."""


@pytree_dataclass
class Scenario:
    """Operator trace, obstacle field and initial configuration (see the module docstring)."""

    joystick: jax.Array  # (..., T, 2) [m/s]
    obstacles: jax.Array  # (..., K, 2) [m]
    obstacle_mask: jax.Array  # (..., K) bool
    q0: jax.Array  # (..., 7)
    dt: float = static_field(0.01)

    @property
    def batch_size(self) -> int:
        """Leading batch size N (1 for a single scenario)."""
        return self.joystick.shape[0] if self.joystick.ndim == 3 else 1

    @property
    def horizon(self) -> int:
        """Number of control steps T."""
        return self.joystick.shape[-2]

    def __getitem__(self, index) -> Scenario:
        """Scenario(s) ``index`` of a batch (an int gives one scenario, a slice a smaller batch)."""
        return jax.tree_util.tree_map(lambda x: x[index], self)


# --------------------------------------------------------------------------------------------------
# Random generators
# --------------------------------------------------------------------------------------------------


#: The longest horizon of a random scenario or a scenario file [control steps]: 10**6 (2.8 h at
#: 100 Hz). Steps are indexed with int32 in the generator, and a scenario's set-points take
#: horizon x 8 bytes.
MAX_HORIZON = 10**6
#: The most obstacle slots of a scenario file.
MAX_OBSTACLE_SLOTS = 1024


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Static parameters of the random scenario generator.

    Attributes:
      horizon: control steps T per scenario.
      dt: [s] control period.
      n_obstacles: K, obstacle slots per field (0: an empty field, one masked slot).
      obstacle_fill: in [0, 1]: probability that a slot holds an obstacle (density control).
      layout: "uniform" (spread over an annulus), "clusters" (groups of obstacles) or
        "corridor" (two rows of obstacles along a random direction through the start).
      extent: [m] outer radius of the field around the start.
      free_radius: [m] no obstacle within this distance of the start (no start in collision).
      max_speed: [m/s] largest joystick magnitude (full stick), above the robot's speed cap.
      aggressiveness: in [0, 1]: shorter segments, sharper turns, more reversals and pushes.
    """

    horizon: int = 2000
    dt: float = 0.01
    n_obstacles: int = 12
    obstacle_fill: float = 0.8
    layout: str = "uniform"
    extent: float = 4.0
    free_radius: float = 1.0
    max_speed: float = 0.5
    aggressiveness: float = 0.5

    def __post_init__(self):
        checks = {
            "horizon": (
                self.horizon,
                isinstance(self.horizon, int) and 1 <= self.horizon <= MAX_HORIZON,
                f"an integer in [1, {MAX_HORIZON}]",
            ),
            "dt": (self.dt, self.dt > 0, "> 0 [s]"),
            "n_obstacles": (
                self.n_obstacles,
                isinstance(self.n_obstacles, int) and self.n_obstacles >= 0,
                "an integer >= 0",
            ),
            "obstacle_fill": (self.obstacle_fill, 0 <= self.obstacle_fill <= 1, "in [0, 1]"),
            "layout": (
                self.layout,
                self.layout in ("uniform", "clusters", "corridor"),
                "'uniform', 'clusters' or 'corridor'",
            ),
            "extent": (self.extent, self.extent > self.free_radius, f"> free_radius = {self.free_radius} [m]"),
            "free_radius": (self.free_radius, self.free_radius > 0, "> 0 [m]"),
            "max_speed": (self.max_speed, self.max_speed > 0, "> 0 [m/s]"),
            "aggressiveness": (self.aggressiveness, 0 <= self.aggressiveness <= 1, "in [0, 1]"),
        }
        for name, (value, ok, expected) in checks.items():
            if not ok:
                raise ValueError(f"GeneratorConfig.{name} = {value!r}: expected {expected}")


def random_joystick(key: jax.Array, config: GeneratorConfig) -> jax.Array:
    """A joystick trace (T, 2) [m/s] that looks like a person driving a stick.

    Segments of roughly constant direction and speed (0.6-4 s, shorter when aggressive) follow one
    another; at each new segment the operator turns (Gaussian, sharper when aggressive), sometimes
    reverses, sometimes pauses, and sometimes pushes the stick to full magnitude. The hand moves
    the stick smoothly: the piecewise-constant command passes through a 0.15 s first-order lag.
    """
    a = config.aggressiveness
    total = config.horizon * config.dt
    mean_len = 2.3 - 1.3 * a
    n_seg = math.ceil(total / 0.6) + 1
    k = jax.random.split(key, 7)
    lengths = jax.random.uniform(k[0], (n_seg,), minval=0.6, maxval=2 * mean_len - 0.6)
    turns = jax.random.normal(k[1], (n_seg,)) * (0.4 + 1.2 * a)
    reverse = jax.random.uniform(k[2], (n_seg,)) < 0.05 + 0.15 * a
    heading = jnp.cumsum(turns + jnp.pi * reverse) + jax.random.uniform(k[3], (), maxval=2 * jnp.pi)
    speed = jax.random.uniform(k[4], (n_seg,), minval=0.15, maxval=0.8) * config.max_speed
    pause = jax.random.uniform(k[5], (n_seg,)) < 0.12
    push = jax.random.uniform(k[6], (n_seg,)) < 0.05 + 0.2 * a
    speed = jnp.where(push, config.max_speed, jnp.where(pause, 0.0, speed))
    ends = jnp.cumsum(lengths)
    t = (jnp.arange(config.horizon) + 0.5) * config.dt
    seg = jnp.minimum(jnp.searchsorted(ends, t), n_seg - 1)
    raw = speed[seg, None] * jnp.stack([jnp.cos(heading[seg]), jnp.sin(heading[seg])], axis=-1)
    # A standing start: the stick is released at t = 0.
    raw = raw.at[0].set(0.0)
    lag = 1.0 - math.exp(-config.dt / 0.15)

    def smooth(prev, target):
        nxt = prev + lag * (target - prev)
        return nxt, nxt

    _, trace = jax.lax.scan(smooth, jnp.zeros(2), raw)
    return trace


def random_obstacles(key: jax.Array, config: GeneratorConfig, start: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Obstacles (K, 2) [m] and mask (K,) around ``start`` (2,), none within ``free_radius``.

    With ``n_obstacles = 0`` the field is empty: one slot, masked out (K = 1), so every
    reduction over obstacles has something to reduce."""
    n = config.n_obstacles
    if n == 0:
        return jnp.zeros((1, 2), start.dtype), jnp.zeros((1,), bool)
    k = jax.random.split(key, 6)
    lo2, hi2 = config.free_radius**2, config.extent**2
    if config.layout == "uniform":
        r = jnp.sqrt(jax.random.uniform(k[0], (n,), minval=lo2, maxval=hi2))
        ang = jax.random.uniform(k[1], (n,), maxval=2 * jnp.pi)
        pts = r[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
    elif config.layout == "clusters":
        n_clusters = max(1, n // 4)
        cr = jnp.sqrt(jax.random.uniform(k[0], (n_clusters,), minval=lo2, maxval=hi2))
        ca = jax.random.uniform(k[1], (n_clusters,), maxval=2 * jnp.pi)
        centres = cr[:, None] * jnp.stack([jnp.cos(ca), jnp.sin(ca)], axis=-1)
        member = jnp.arange(n) % n_clusters
        pts = centres[member] + 0.3 * jax.random.normal(k[2], (n, 2))
    else:  # corridor: two rows 1.6 m apart along a random direction through the start
        ang = jax.random.uniform(k[1], (), maxval=2 * jnp.pi)
        along = jnp.stack([jnp.cos(ang), jnp.sin(ang)])
        side = jnp.where(jnp.arange(n) % 2 == 0, 1.0, -1.0)
        s = jax.random.uniform(k[0], (n,), minval=-config.extent, maxval=config.extent)
        jitter = 0.1 * jax.random.normal(k[2], (n,))
        pts = s[:, None] * along[None] + (0.8 * side + jitter)[:, None] * jnp.stack([-along[1], along[0]])[None]
    # Push anything inside the free zone out to its edge (radially).
    dist = jnp.linalg.norm(pts, axis=-1, keepdims=True)
    safe = jnp.where(dist > 1e-6, dist, 1.0)
    pts = jnp.where(dist < config.free_radius, pts / safe * config.free_radius * 1.001, pts)
    pts = jnp.where(dist < 1e-6, jnp.array([[config.free_radius * 1.001, 0.0]]), pts)
    mask = jax.random.uniform(k[3], (n,)) < config.obstacle_fill
    return start[None] + pts, mask


def random_configuration(key: jax.Array, robot: Robot) -> jax.Array:
    """Initial configuration (7,): arm joints uniform in the middle 70 % of their range (away
    from the stretched singularity qb2 ~ 0), platform at the origin with a random heading."""
    k = jax.random.split(key, 3)
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    mid, half = 0.5 * (lo + hi), 0.35 * (hi - lo)
    qb = mid + half * jax.random.uniform(k[0], (2,), minval=-1.0, maxval=1.0)
    # Keep |qb2| >= 0.3 rad so the arm does not start stretched.
    qb2 = jnp.where(jnp.abs(qb[1]) < 0.3, jnp.where(qb[1] >= 0, 0.3, -0.3), qb[1])
    theta = jax.random.uniform(k[1], (), minval=-jnp.pi, maxval=jnp.pi)
    zero = jnp.zeros(())
    return jnp.stack([qb[0], qb2, zero, zero, theta, zero, zero])


def random_scenario(key: jax.Array, config: GeneratorConfig, robot: Robot) -> Scenario:
    """One random scenario (a single-scenario function; batch it with :func:`random_scenarios`)."""
    k_joy, k_obs, k_q = jax.random.split(key, 3)
    q0 = random_configuration(k_q, robot)
    obstacles, mask = random_obstacles(k_obs, config, q0[2:4])
    dtype = float_dtype()
    return Scenario(
        joystick=random_joystick(k_joy, config).astype(dtype),
        obstacles=obstacles.astype(dtype),
        obstacle_mask=mask,
        q0=q0.astype(dtype),
        dt=config.dt,
    )


def random_scenarios(
    key: jax.Array, n: int, config: GeneratorConfig = GeneratorConfig(), robot: Robot | None = None, start: int = 0
) -> Scenario:
    """Scenarios ``start .. start + n - 1`` of the stream defined by ``key`` (N leading axis).

    Scenario i depends only on ``(key, i)``, so any chunking of the stream gives the same scenarios.
    """
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n = {n!r}: expected an integer >= 1 scenarios")
    robot = Robot() if robot is None else robot
    data, impl = key_parts(key)
    return draw_program(config, n, impl)(data, jnp.int32(start), robot)


def key_parts(key: jax.Array) -> tuple[jax.Array, str]:
    """A stream's key as its raw data and the name of its PRNG implementation (a legacy
    ``uint32`` key is the default implementation's data)."""
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key), str(jax.random.key_impl(key))
    return key, str(jax.random.key_impl(jax.random.wrap_key_data(key)))


@programs.kept(maxsize=32)
def draw_program(config: GeneratorConfig, n: int, impl: str) -> Callable:
    """The jitted program ``(key_data, start, robot) -> Scenario`` of scenarios ``start .. start +
    n - 1`` of a stream (``key_data``: the raw data of the stream's key, of PRNG implementation
    ``impl``; ``start``: an int32 scalar, traced, so every block of ``n`` shares the program)."""

    def draw(key_data, start, robot):
        key = jax.random.wrap_key_data(key_data, impl=impl)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(start + jnp.arange(n, dtype=jnp.int32))
        return jax.vmap(lambda k: random_scenario(k, config, robot))(keys)

    return jax.jit(draw)


# --------------------------------------------------------------------------------------------------
# The scripted mission of the reproduction (paper section 5)
# --------------------------------------------------------------------------------------------------

#: Legs of the scripted operator: (duration [s], heading [deg], stick magnitude [m/s]).
PAPER_LEGS = (
    (1.0, 0.0, 0.0),
    (12.0, 0.0, 0.3),
    (1.0, 0.0, 0.0),
    (8.0, 50.0, 0.35),
    (6.0, 90.0, 0.5),
    (1.5, 90.0, 0.0),
    (12.0, 180.0, 0.3),
    (7.0, 250.0, 0.3),
    (1.0, 250.0, 0.0),
    (10.0, 330.0, 0.4),
    (2.0, 330.0, 0.0),
)


def paper_scenario(dt: float = 0.01) -> Scenario:
    """A long teleoperation mission through ten point obstacles, like the paper's Fig. 5.

    The operator drives east, north-east, north (pushing the stick above the speed cap), west,
    south-west and back east-south-east, with short pauses; the obstacles stand along the route
    of the platform, alternately 0.45 m either side of the end-effector's nominal path, so the
    platform has to leave that path and go round them.
    """
    smoothing = 1.0 - math.exp(-dt / 0.15)
    rows, heading_now = [], 0.0
    for duration, heading, speed in PAPER_LEGS:
        steps = round(duration / dt)
        h = math.radians(heading)
        rows.append(np.tile([speed * math.cos(h), speed * math.sin(h)], (steps, 1)))
        heading_now = h
    del heading_now
    raw = np.concatenate(rows)
    trace = np.zeros_like(raw)
    prev = np.zeros(2)
    for i, target in enumerate(raw):
        prev = prev + smoothing * (target - prev)
        trace[i] = prev
    q0 = np.array([0.6, -1.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    xi0 = np.asarray(_xi0(q0))
    path = xi0 + np.cumsum(trace * dt, axis=0)
    # Ten obstacles, spread along the route (skipping its first metre), alternating sides.
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arclen = np.concatenate([[0.0], np.cumsum(seg)])
    stations = np.linspace(1.3, arclen[-1] - 1.0, 10)
    obstacles = []
    for j, s in enumerate(stations):
        i = int(np.searchsorted(arclen, s))
        tangent = trace[i] / max(np.linalg.norm(trace[i]), 1e-9)
        normal = np.array([-tangent[1], tangent[0]])
        obstacles.append(path[i] + (0.45 if j % 2 == 0 else -0.45) * normal)
    dtype = float_dtype()
    return Scenario(
        joystick=jnp.asarray(trace, dtype),
        obstacles=jnp.asarray(np.array(obstacles), dtype),
        obstacle_mask=jnp.ones((len(obstacles),), bool),
        q0=jnp.asarray(q0, dtype),
        dt=dt,
    )


def _xi0(q0):
    from jaxmobman.model.kinematics import end_effector

    return end_effector(Robot(), jnp.asarray(q0, float_dtype()))


# --------------------------------------------------------------------------------------------------
# Scenario files (.npz)
# --------------------------------------------------------------------------------------------------


def _batched(scenarios: Scenario) -> Scenario:
    if scenarios.joystick.ndim == 2:
        return jax.tree_util.tree_map(lambda x: x[None], scenarios)
    return scenarios


def validate_scenarios(scenarios: Scenario, robot: Robot | None = None, source: str = "scenarios") -> None:
    """Check a batch of scenarios before running it.

    Raises:
      ScenarioError: naming the array, the first bad scenario index and the problem: wrong shape,
        NaN or Inf, a platform starting in collision, q0 outside the joint limits, dt <= 0.
    """
    robot = Robot() if robot is None else robot
    sc = _batched(scenarios)
    joy, obs, mask, q0 = (np.asarray(x) for x in (sc.joystick, sc.obstacles, sc.obstacle_mask, sc.q0))
    _check_arrays(source, joy, float(sc.dt), obs, mask, q0)
    lim = np.asarray(robot.joint_limits)
    outside = (q0[:, :2] < lim[:, 0]) | (q0[:, :2] > lim[:, 1])
    if outside.any():
        i, j = np.argwhere(outside)[0]
        raise ScenarioError(
            f"{source}: q0[{i}, {j}] = {q0[i, j]:.4g} rad is outside the joint limits "
            f"[{lim[j, 0]:.4g}, {lim[j, 1]:.4g}] of qb{j + 1}"
        )
    clearance = np.linalg.norm(q0[:, None, 2:4] - obs, axis=-1) - float(robot.platform_radius)
    touching = (clearance <= 0) & mask
    if touching.any():
        i, k = np.argwhere(touching)[0]
        raise ScenarioError(
            f"{source}: scenario {i} starts in collision: obstacles[{i}, {k}] = {obs[i, k].tolist()} is "
            f"{clearance[i, k] + float(robot.platform_radius):.3g} m from the platform centre "
            f"(platform radius {float(robot.platform_radius):.3g} m)"
        )


def _check_arrays(source, joy, dt, obs, mask, q0) -> None:
    if not (np.isfinite(dt) and dt > 0):
        raise ScenarioError(f"{source}: dt = {dt}: expected a positive control period [s]")
    if joy.ndim != 3 or joy.shape[-1] != 2 or joy.shape[1] < 1:
        raise ScenarioError(f"{source}: joystick has shape {joy.shape}: expected (N, T, 2) with T >= 1")
    n = joy.shape[0]
    if n < 1:
        raise ScenarioError(f"{source}: joystick holds no scenario (N = 0)")
    if obs.ndim != 3 or obs.shape[0] != n or obs.shape[-1] != 2:
        raise ScenarioError(f"{source}: obstacles has shape {obs.shape}: expected (N={n}, K, 2)")
    if mask.shape != obs.shape[:2]:
        raise ScenarioError(f"{source}: obstacle_mask has shape {mask.shape}: expected (N, K) = {obs.shape[:2]}")
    if mask.dtype != np.bool_:
        raise ScenarioError(f"{source}: obstacle_mask has dtype {mask.dtype}: expected bool")
    if q0.shape != (n, 7):
        raise ScenarioError(f"{source}: q0 has shape {q0.shape}: expected (N, 7) = ({n}, 7)")
    for name, arr in (("joystick", joy), ("obstacles", obs), ("q0", q0)):
        if not np.issubdtype(arr.dtype, np.floating):
            raise ScenarioError(f"{source}: {name} has dtype {arr.dtype}: expected a float array")
        bad = ~np.isfinite(arr)
        if bad.any():
            index = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ScenarioError(f"{source}: {name}{list(index)} = {arr[index]}: expected finite values")


def save_scenarios(path: str | Path, scenarios: Scenario, extra: dict | None = None) -> Path:
    """Write scenarios to ``path`` atomically (temp file + rename).

    The format: an .npz with ``joystick`` (N, T, 2), ``dt`` (), ``obstacles`` (N, K, 2),
    ``obstacle_mask`` (N, K) bool and ``q0`` (N, 7), the fields of :class:`Scenario`.

    ``extra``: more named arrays to store beside them (e.g. a teleoperation session's live
    trajectory); :func:`load_scenarios` ignores them."""
    sc = _batched(scenarios)
    path = Path(path)
    arrays = {
        "joystick": np.asarray(sc.joystick),
        "dt": np.asarray(sc.dt, np.float64),
        "obstacles": np.asarray(sc.obstacles),
        "obstacle_mask": np.asarray(sc.obstacle_mask, bool),
        "q0": np.asarray(sc.q0),
    }
    for name in extra or {}:
        if name in arrays:
            raise ValueError(f"save_scenarios: extra array {name!r} would replace a scenario array")
    arrays.update({k: np.asarray(v) for k, v in (extra or {}).items()})
    atomic_write(path, lambda f: np.savez(f, **arrays))
    return path


#: Most bytes of array data a scenario file may hold, read from the arrays' headers before loading.
MAX_FILE_BYTES = 4 << 30
#: Physical ranges of a scenario file's values (all finite in float32 well within them).
LIMITS = {
    "dt": (1e-4, 1.0),  # [s] control period
    "joystick": 20.0,  # [m/s] largest set-point component
    "obstacles": 1e4,  # [m] largest coordinate
    "q0": 1e4,  # [m, rad] largest coordinate or angle
}
#: Arrays with one row per scenario (``max_n`` limits how many rows are read).
PER_SCENARIO = ("joystick", "obstacles", "obstacle_mask", "q0")


def _short(text: object, limit: int = 160) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _rows(source: str, name: str, shape: tuple, max_n: int | None) -> int | None:
    """How many rows of ``name`` to read (None: all), its header's other dimensions checked first."""
    bounds = {"joystick": (1, MAX_HORIZON, "horizon"), "obstacles": (1, MAX_OBSTACLE_SLOTS, "obstacle slots")}
    if name in bounds and len(shape) >= 2:
        axis, most, what = bounds[name]
        if shape[axis] > most:
            raise ScenarioError(
                f"{source}: {name} has shape {shape}: a {what} of {shape[axis]}; expected at most {most}"
            )
    return max_n if name in PER_SCENARIO else None


def _read_npz(path: Path, max_n: int | None) -> dict[str, np.ndarray]:
    """The arrays of an .npz archive (:func:`jaxmobman.runtime.safe_files.read_npz`: a regular file, each
    header checked before its data is read, no pickles, at most :data:`MAX_FILE_BYTES`), at most
    ``max_n`` rows of the per-scenario arrays."""
    from jaxmobman.runtime.safe_files import read_npz

    source_name = str(path)
    return read_npz(
        path,
        MAX_FILE_BYTES,
        error=ScenarioError,
        what="a scenario file (.npz)",
        rows=lambda name, shape: _rows(source_name, name, shape, max_n),
        limit_note="" if max_n is None else " (even with --n limiting the rows read)",
    )


def _check_ranges(source: str, arrays: dict) -> None:
    for name in ("joystick", "obstacles", "q0"):
        arr = arrays.get(name)
        if arr is None:
            continue
        if not np.issubdtype(arr.dtype, np.floating):
            raise ScenarioError(f"{source}: {name} has dtype {arr.dtype}: expected a real float array")
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(arr) | (np.abs(arr) > LIMITS[name])
        if bad.any():
            index = tuple(int(v) for v in np.argwhere(bad)[0])
            raise ScenarioError(
                f"{source}: {name}{list(index)} = {_short(arr[index], 40)}: expected a finite value within "
                f"+-{LIMITS[name]:g}"
            )


def load_scenarios(path: str | Path, robot: Robot | None = None, max_n: int | None = None) -> Scenario:
    """Read and validate a scenario file (.npz, the format of :func:`save_scenarios`).

    ``obstacle_mask`` defaults to all True and ``q0`` to the arm at (0.6, -1.2) rad, platform at the
    origin facing +x; a file with no obstacle slot (K = 0) gets one empty slot. ``max_n`` reads at
    most that many scenarios. Every array's header is checked before its data is read (no pickled
    objects, at most :data:`MAX_FILE_BYTES`), and values must be finite and within :data:`LIMITS`.

    Raises:
      ScenarioError: naming the file and the problem: missing, empty, truncated or not an .npz
        archive, a missing array, a dtype, a shape, a value out of range, or any problem
        :func:`validate_scenarios` finds. Nothing is written.
    """
    path = Path(path)
    source = str(path)
    if max_n is not None and not (isinstance(max_n, int) and max_n >= 1):
        raise ValueError(f"load_scenarios: max_n = {max_n!r}: expected an integer >= 1 or None")
    arrays = _read_npz(path, max_n)
    for name in ("joystick", "dt", "obstacles"):
        if name not in arrays:
            raise ScenarioError(f"{source}: missing array '{name}' (has {_short(sorted(arrays))})")
    joy = arrays["joystick"]
    raw_dt = arrays["dt"]
    if raw_dt.size != 1:
        raise ScenarioError(f"{source}: dt has shape {raw_dt.shape}: expected a scalar [s]")
    if not (np.issubdtype(raw_dt.dtype, np.floating) or np.issubdtype(raw_dt.dtype, np.integer)):
        raise ScenarioError(f"{source}: dt has dtype {raw_dt.dtype}: expected a real number [s]")
    dt = float(raw_dt.reshape(()))
    lo, hi = LIMITS["dt"]
    if not (np.isfinite(dt) and lo <= dt <= hi):
        raise ScenarioError(f"{source}: dt = {dt:.4g}: expected a control period in [{lo:g}, {hi:g}] s")
    _check_ranges(source, arrays)
    obs = arrays["obstacles"]
    n = joy.shape[0] if joy.ndim >= 1 else 0
    mask = arrays.get("obstacle_mask", np.ones(obs.shape[:2], bool) if obs.ndim == 3 else np.ones((0,), bool))
    if obs.ndim == 3 and obs.shape[1] == 0 and mask.shape == obs.shape[:2]:  # K = 0: one empty slot
        obs = np.zeros((obs.shape[0], 1, 2), obs.dtype)
        mask = np.zeros((obs.shape[0], 1), bool)
    default_q0 = np.array([0.6, -1.2, 0, 0, 0, 0, 0], np.float64)
    q0 = arrays.get("q0", np.tile(default_q0, (max(n, 0), 1)))
    _check_arrays(source, joy, dt, obs, mask, q0)
    dtype = float_dtype()
    sc = Scenario(
        joystick=jnp.asarray(joy, dtype),
        obstacles=jnp.asarray(obs, dtype),
        obstacle_mask=jnp.asarray(mask, bool),
        q0=jnp.asarray(q0, dtype),
        dt=dt,
    )
    validate_scenarios(sc, robot, source)
    return sc
