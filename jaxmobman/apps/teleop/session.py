"""One live robot: the jitted controller and plant stepped once per control period from the latest
joystick value, with obstacles edited on line and recording to a scenario file.

The live loop runs :func:`jaxmobman.sim.rollout.closed_loop_step`, the very step :func:`~jaxmobman.sim.rollout.rollout`
scans, with the same traced robot and gains, so a recording replayed by ``jaxmobman sweep
--scenarios FILE`` (or :func:`~jaxmobman.sim.rollout.rollout`) follows the live trajectory: the loop is
deterministic given the recorded set-points (``tests/test_teleop.py`` checks the replay).
"""

from __future__ import annotations

import collections
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman.apps.teleop.protocol import PICK_RADIUS
from jaxmobman.controllers import constraint_names
from jaxmobman.controllers.paper import PaperController
from jaxmobman.core.checks import float_dtype
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.runtime import programs
from jaxmobman.sim.rollout import closed_loop_step, init_carry
from jaxmobman.sim.scenario import Scenario, paper_scenario, save_scenarios

#: Obstacle slots of a live session (a recording's scenario has this many).
MAX_OBSTACLES = 16
#: Operator speed [m/s] at full joystick deflection.
MAX_SPEED = 0.3
#: Longest recording, in control steps (10 minutes at 100 Hz).
MAX_RECORDING_STEPS = 60_000

# Row of the flat vector a step returns.
_Q, _XI, _XI_REF, _XI_DOT_F, _U = slice(0, 7), slice(7, 9), slice(9, 11), slice(11, 13), slice(13, 17)
_ALPHA, _BETA, _ACTIVE, _POTENTIAL, _CLEARANCE = 17, 18, 19, 20, 21


@programs.kept(maxsize=8)
def _step_function(plant, controller, dt: float):
    """``jit((carry, xi_dot_cmd, obstacles, mask, robot, gains) -> (carry, flat row))``, shared by sessions."""

    def step(carry, xi_dot_cmd, obstacles, mask, robot, gains):
        carry, row = closed_loop_step(plant, controller, robot, gains, obstacles, mask, dt, carry, xi_dot_cmd)
        flat = jnp.concatenate(
            [
                row.q,
                row.xi,
                row.xi_ref,
                row.xi_dot_f,
                row.u_cmd,
                jnp.stack([row.alpha, row.beta, row.active.astype(row.alpha.dtype), row.potential, row.clearance]),
            ]
        )
        return carry, flat

    return jax.jit(step)


@programs.kept(maxsize=8)
def _init_function(plant, controller, n_obstacles: int):
    return jax.jit(lambda robot, gains, q0: init_carry(plant, controller, robot, gains, q0, n_obstacles))


class LiveSession:
    """One robot under the controller, stepped by :meth:`step` (no clock: the server keeps time).

    Args:
      plant: the plant (``KinematicPlant()``, ``MJXPlant(robot)``, ...).
      scenario: initial configuration and obstacles (its first scenario; the paper's mission when
        None); its joystick is not used.
      robot, gains: defaults when None.
      dt: control period [s] (the scenario's when given).
      max_speed: operator speed [m/s] at full deflection.
      controller: any :class:`~jaxmobman.controllers.Controller` (default ``PaperController()``).
    """

    def __init__(
        self,
        plant,
        scenario: Scenario | None = None,
        robot: Robot | None = None,
        gains: Gains | None = None,
        dt: float | None = None,
        max_speed: float = MAX_SPEED,
        controller=None,
    ):
        self.plant = plant
        self.controller = PaperController() if controller is None else controller
        self.constraint_names = constraint_names(self.controller)
        self.robot = Robot() if robot is None else robot
        self.gains = Gains() if gains is None else gains
        base = paper_scenario() if scenario is None else scenario
        if np.asarray(base.q0).ndim == 2:
            base = base[0]
        self.dt = float(base.dt if dt is None else dt)
        self.max_speed = float(max_speed)
        dtype = float_dtype()
        self.q_initial = np.asarray(base.q0, dtype)
        obstacles = np.zeros((MAX_OBSTACLES, 2), dtype)
        mask = np.zeros((MAX_OBSTACLES,), bool)
        given = np.asarray(base.obstacles)[np.asarray(base.obstacle_mask, bool)][:MAX_OBSTACLES]
        obstacles[: len(given)] = given
        mask[: len(given)] = True
        self.obstacles_initial = (obstacles.copy(), mask.copy())
        self._step = _step_function(plant, self.controller, self.dt)
        self._init = _init_function(plant, self.controller, MAX_OBSTACLES)
        self.latencies: collections.deque[float] = collections.deque(maxlen=1000)
        self.reset()

    # ---- state -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the initial configuration and obstacles, at rest; drops a recording."""
        self.obstacles, self.mask = (a.copy() for a in self.obstacles_initial)
        self._restart(self.q_initial)
        self.step_count = 0
        self.joystick = np.zeros(2, self.q_initial.dtype)
        self.recording: dict | None = None
        self.row = self._first_row()

    def _restart(self, q0: np.ndarray) -> None:
        self.carry = self._init(self.robot, self.gains, jnp.asarray(q0))
        self.q0 = np.asarray(q0).copy()

    def _first_row(self) -> np.ndarray:
        row = np.zeros(22, self.q_initial.dtype)
        row[_Q] = self.q0
        return row

    def warm_up(self) -> float:
        """Compile the step (once per plant and period for every session); returns seconds."""
        t0 = time.perf_counter()
        _, flat = self._step(self.carry, jnp.zeros(2, self.q0.dtype), self.obstacles, self.mask, self.robot, self.gains)
        jax.block_until_ready(flat)
        return time.perf_counter() - t0

    def set_joystick(self, x: float, y: float) -> None:
        """Joystick deflection in the unit disc (validated by the protocol) -> set-point [m/s]."""
        self.joystick = np.asarray([x * self.max_speed, y * self.max_speed], self.q0.dtype)

    def step(self) -> np.ndarray:
        """One control period with the current joystick; returns the flat row (see :meth:`state`)."""
        t0 = time.perf_counter()
        command = self.joystick
        self.carry, flat = self._step(self.carry, command, self.obstacles, self.mask, self.robot, self.gains)
        row = np.asarray(flat)
        self.latencies.append(time.perf_counter() - t0)
        if self.recording is not None:
            rec = self.recording
            rec["joystick"].append(command.copy())
            rec["q"].append(row[_Q].copy())
            rec["xi"].append(row[_XI].copy())
            if len(rec["joystick"]) >= MAX_RECORDING_STEPS:
                rec["full"] = True
        self.row = row
        self.step_count += 1
        return row

    def state(self) -> dict:
        """The protocol's ``state`` fields of the latest step (plain Python numbers)."""
        row = self.row
        active = int(row[_ACTIVE])
        latencies = np.asarray(self.latencies) if self.latencies else np.zeros(1)
        return {
            "step": self.step_count,
            "t": self.step_count * self.dt,
            "q": row[_Q].tolist(),
            "xi": row[_XI].tolist(),
            "xi_ref": row[_XI_REF].tolist(),
            "xi_dot_cmd": self.joystick.tolist(),
            "xi_dot_f": row[_XI_DOT_F].tolist(),
            "u": row[_U].tolist(),
            "speed_cmd": float(np.linalg.norm(self.joystick)),
            "speed_filtered": float(np.linalg.norm(row[_XI_DOT_F])),
            "alpha": float(row[_ALPHA]),
            "beta": float(row[_BETA]),
            "active": self.constraint_names[active] if 0 <= active < len(self.constraint_names) else str(active),
            "active_index": active,
            "potential": float(row[_POTENTIAL]),
            "clearance": float(row[_CLEARANCE]) if self.mask.any() else None,
            "obstacles": self.obstacles[self.mask].tolist(),
            "recording": self.recording is not None,
            "recorded_steps": 0 if self.recording is None else len(self.recording["joystick"]),
            "step_s": float(latencies[-1]),
            "step_p99_s": float(np.percentile(latencies, 99)),
        }

    # ---- obstacles ---------------------------------------------------------------------------

    def add_obstacle(self, x: float, y: float) -> str | None:
        """Put an obstacle at (x, y); returns why not, or None."""
        if self.recording is not None:
            return "add_obstacle: not while recording (a scenario file holds one obstacle field)"
        free = np.flatnonzero(~self.mask)
        if free.size == 0:
            return f"add_obstacle: all {MAX_OBSTACLES} obstacle slots are taken; remove one first"
        q = self.row[_Q]
        gap = float(np.hypot(x - q[2], y - q[3])) - float(self.robot.platform_radius)
        if gap <= 0.05:
            return f"add_obstacle: ({x:.2f}, {y:.2f}) is on the platform (clearance {gap:.2f} m); place it farther"
        self.obstacles[free[0]] = (x, y)
        self.mask[free[0]] = True
        return None

    def remove_obstacle(self, x: float | None = None, y: float | None = None, index: int | None = None) -> str | None:
        """Remove slot ``index``, or the obstacle nearest (x, y) within the pick radius; returns why not."""
        if self.recording is not None:
            return "remove_obstacle: not while recording (a scenario file holds one obstacle field)"
        if index is not None:
            if not (index < MAX_OBSTACLES and self.mask[index]):
                return f"remove_obstacle: slot {index} holds no obstacle"
            self.mask[index] = False
            return None
        if not self.mask.any():
            return "remove_obstacle: there is no obstacle"
        dist = np.where(self.mask, np.hypot(self.obstacles[:, 0] - x, self.obstacles[:, 1] - y), np.inf)
        k = int(np.argmin(dist))
        if dist[k] > PICK_RADIUS:
            return f"remove_obstacle: no obstacle within {PICK_RADIUS} m of ({x:.2f}, {y:.2f})"
        self.mask[k] = False
        return None

    # ---- recording ---------------------------------------------------------------------------

    def start_recording(self) -> str | None:
        """Put the robot at rest where it stands and start keeping every step's set-point."""
        if self.recording is not None:
            return "record: already recording"
        self._restart(self.row[_Q])
        self.recording = {
            "q0": self.q0.copy(),
            "obstacles": self.obstacles.copy(),
            "mask": self.mask.copy(),
            "joystick": [],
            "q": [],
            "xi": [],
        }
        return None

    def stop_recording(self, path: str | Path) -> tuple[Path | None, int, str | None]:
        """Write the recording as a one-scenario file (the format of
        :func:`~jaxmobman.sim.scenario.save_scenarios`); returns (path, steps, error)."""
        rec, error = self.detach_recording()
        if error is not None:
            return None, 0 if rec is None else len(rec["joystick"]), error
        path, steps = write_recording(rec, path, self.dt)
        return path, steps, None

    def detach_recording(self) -> tuple[dict | None, str | None]:
        """End the recording and hand it over (to be written by :func:`write_recording`, which may
        run in another thread: the session no longer touches it); ``(recording, error)``."""
        rec = self.recording
        if rec is None:
            return None, "record: not recording"
        self.recording = None
        if len(rec["joystick"]) < 2:
            return rec, "record: nothing recorded (fewer than 2 control steps)"
        return rec, None


def write_recording(rec: dict, path: str | Path, dt: float) -> tuple[Path, int]:
    """Write a detached recording as a one-scenario file; returns ``(path, steps)``."""
    steps = len(rec["joystick"])
    scenario = Scenario(  # NumPy arrays: this may run off the event loop's thread
        joystick=np.stack(rec["joystick"])[None],
        obstacles=np.asarray(rec["obstacles"])[None],
        obstacle_mask=np.asarray(rec["mask"])[None],
        q0=np.asarray(rec["q0"])[None],
        dt=dt,
    )
    # The live trajectory travels with the file (extra arrays, ignored by load_scenarios), so a
    # replay can be checked against it.
    live = {"live_q": np.stack(rec["q"])[None], "live_xi": np.stack(rec["xi"])[None]}
    return save_scenarios(path, scenario, extra=live), steps
