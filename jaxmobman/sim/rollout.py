"""The closed loop: controller and plant stepped together over one scenario (lax.scan)."""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, NamedTuple

import jax

from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot
from jaxmobman.plants import check_robot
from jaxmobman.sim.scenario import Scenario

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


def traced_rollout(
    plant, controller, robot: Robot, gains: Gains, scenario: Scenario, checkpoint: bool = False
) -> Trajectory:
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
def rollout_jit(plant, controller, robot: Robot, gains: Gains, scenario: Scenario) -> Trajectory:
    return traced_rollout(plant, controller, robot, gains, scenario)


@functools.partial(jax.jit, static_argnums=(0, 1))
def batch_rollout_jit(plant, controller, robot: Robot, gains: Gains, scenarios: Scenario) -> Trajectory:
    return jax.vmap(lambda sc: traced_rollout(plant, controller, robot, gains, sc))(scenarios)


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
    return rollout_jit(plant, controller, robot, gains, scenario)


def batch_rollout(plant, controller: Controller, robot: Robot, gains: Gains, scenarios: Scenario) -> Trajectory:
    """:func:`rollout` vmapped over a batch of scenarios (leading axis N); same robot and gains."""
    check_robot(plant, robot)
    return batch_rollout_jit(plant, controller, robot, gains, scenarios)
