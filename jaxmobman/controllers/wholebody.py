r"""Whole-body reactive QP controllers: every constraint at once as a velocity damper.

The formulation of Haviland & Corke (NEO, 2021) and Haviland, Sünderhauf & Corke (Holistic,
RA-L 2022), for this robot. The decision is the input :math:`u` (4) and a task slack
:math:`\delta` (2):

.. math::
   \min_{u,\delta}\; \tfrac12 (u - u_0)^T M_x (u - u_0) + \tfrac12 \lambda \|\delta\|^2
   \quad\text{s.t.}\quad \bar J u + \delta = \nu,\qquad l \le u \le h,

- :math:`\nu = \dot\xi^*_f + W(\xi^*_f - \xi)`: the paper's operational reference (the filtered
  set-point, eqs. 4-5, with the W feedback of section 2.3);
- :math:`M_x`: the weight of the paper's pseudo-inverse (``Gains.Mx``), :math:`\lambda`:
  ``Gains.qp_task_weight``;
- :math:`u_0`: the preferred motion. With no bound active and :math:`\lambda \to \infty` the
  minimiser is :math:`\bar J^\star \nu + (I - \bar J^\star \bar J) u_0`, the paper's eq. 3 with
  the :math:`M_x`-weighted pseudo-inverse: the QP is the paper's control law with its
  constraints made hard;
- :math:`[l, h]`: the rated speeds, the rated accelerations about the previous command
  (:math:`|u - u^-| \le \dot u_{max}\Delta t`) and every constraint's velocity damper
  (:meth:`~jaxmobman.constraints.Constraint.damper`), all bounds on single inputs for this robot.

Eliminating :math:`\delta = \nu - \bar J u` leaves a 4-variable box QP, solved by
:func:`jaxmobman.core.boxqp.solve_box_qp` (fixed-iteration interior point on the unrolled rows of
:func:`~jaxmobman.core.boxqp.solve_box_qp_rows`, every iterate inside the box, implicit gradient).
Where a damper asks more braking than the rated accelerations allow, the hardware wins: the
damper's bound is moved to the nearest value the rated accelerations reach (the hardest
braking), and the step is counted as ``infeasible``.

Two controllers share this QP:

- :class:`WholeBodyQP` (``"qp"``): the Holistic controller. :math:`u_0 = -K\,(\nabla^T\mathcal
  P_w S)^T`, the descent of the manipulability potential (Holistic's manipulability term in the
  objective); the set-point filter never slows the operator for a constraint (the slack absorbs
  what the dampers refuse).
- :class:`PaperQP` (``"paper-qp"``): the paper's controller certified by the QP. :math:`u_0` is
  the paper's whole command :math:`u_p + \alpha u_{red}` (its arbitration, tangential motion
  round obstacles and set-point filter with the directional slowing of the operator), and
  :math:`\nu` its operational reference. In free space it is the paper's command; where a bound
  binds, the QP finds the command nearest to it that meets every bound while keeping the task.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxmobman import constraints as cons
from jaxmobman.constraints import DEFAULT_CONSTRAINTS, Bounds, make_context
from jaxmobman.controllers.paper import PaperController
from jaxmobman.controllers.state import ControllerState, ControlOutput
from jaxmobman.core import boxqp
from jaxmobman.core.numerics import safe_div, safe_norm
from jaxmobman.model import setpoint
from jaxmobman.model.gains import Gains
from jaxmobman.model.kinematics import (
    ArmTerms,
    arm_terms,
    end_effector,
    end_effector_xy,
    jbar_columns,
    weighted_pinv_rows,
)
from jaxmobman.model.linalg import is_zero, project_inputs
from jaxmobman.model.robot import Robot


class TaskQP(NamedTuple):
    """The solution of one step's QP."""

    u: jax.Array  # (4,) command, within every bound
    infeasible: jax.Array  # () bool, a damper was beyond the rated accelerations
    residual: jax.Array  # () stationarity residual of the solver (scaled problem)


def hardware_box(robot: Robot, u_prev: jax.Array, dt: float) -> Bounds:
    """The rated speeds intersected with the rated accelerations about the previous command."""
    du = robot.u_dot_max * dt
    return Bounds(jnp.maximum(-robot.u_max, u_prev - du), jnp.minimum(robot.u_max, u_prev + du))


def solve_task_qp(
    robot: Robot,
    gains: Gains,
    cols,
    nu: jax.Array,
    preferred: jax.Array,
    dampers: Bounds,
    u_prev: jax.Array,
    dt: float,
    iterations: int = boxqp.ITERATIONS,
) -> TaskQP:
    r"""The QP of this module at one step, in scalar form.

    ``cols``: the columns of :math:`\bar J` as (x, y) pairs (:func:`~jaxmobman.model.kinematics.jbar_columns`);
    ``nu`` (2,) the operational reference; ``preferred`` (4,) :math:`u_0`; ``dampers`` the
    constraints' bounds (within the rated speeds); ``u_prev`` (4,) the previous command.
    """
    lam, mx = gains.qp_task_weight, gains.Mx
    h = [
        [(mx[i] if i == j else 0.0) + lam * (cols[i][0] * cols[j][0] + cols[i][1] * cols[j][1]) for j in range(4)]
        for i in range(4)
    ]
    g = [-mx[i] * preferred[i] - lam * (cols[i][0] * nu[0] + cols[i][1] * nu[1]) for i in range(4)]
    hw = hardware_box(robot, u_prev, dt)
    lo = jnp.clip(dampers.lower, hw.lower, hw.upper)
    hi = jnp.clip(dampers.upper, hw.lower, hw.upper)
    infeasible = jnp.any(dampers.lower > hw.upper) | jnp.any(dampers.upper < hw.lower)
    h = jnp.stack([jnp.stack(row) for row in h])
    sol = boxqp.solve_box_qp(h, jnp.stack(g), lo, hi, iterations)
    return TaskQP(sol.u, infeasible, sol.residual)


def engaged_constraint(ind: jax.Array, on: jax.Array) -> jax.Array:
    """() int32: the first constraint (in order) whose indicator is below its activation
    threshold, the last one (the default, manipulability) if none: what a QP trajectory records
    as ``active``, the constraint whose damper is engaged."""
    chosen = jnp.asarray(ind.shape[0] - 1, jnp.int32)
    for i in reversed(range(ind.shape[0])):
        chosen = jnp.where(ind[i] < on[i], jnp.int32(i), chosen)
    return chosen


class QPState(NamedTuple):
    """Memory of :class:`WholeBodyQP` between control periods."""

    filter: setpoint.FilterState  # set-point filter
    u_prev: jax.Array  # (4,) command sent at the previous step (0 at rest)


def _check_constraints(owner: str, items) -> None:
    cons.check(owner, items, ("indicator", "thresholds", "damper"))
    if not callable(getattr(items[-1], "gradient", None)):
        raise ValueError(
            f"{owner}.constraints: the last (default) constraint {items[-1]!r} has no method 'gradient': "
            "the QP's objective descends its potential"
        )


@dataclasses.dataclass(frozen=True)
class WholeBodyQP:
    r"""The Holistic / NEO whole-body reactive QP for this robot (see the module docstring).

    Attributes:
      constraints: the constraints whose dampers bound the inputs and whose indicators the
        trajectory records, the default one (manipulability, no damper) last: the objective
        descends its potential (Holistic's manipulability term).
      iterations: interior-point iterations per step (static).
    """

    constraints: tuple = DEFAULT_CONSTRAINTS
    iterations: int = boxqp.ITERATIONS

    def __post_init__(self):
        _check_constraints(type(self).__name__, self.constraints)
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise ValueError(f"{type(self).__name__}.iterations = {self.iterations!r}: expected an integer >= 1")

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> QPState:
        del gains, n_obstacles
        return QPState(setpoint.init(end_effector(robot, q0)), jnp.zeros((4,), q0.dtype))

    def measure(self, robot: Robot, q: jax.Array) -> ArmTerms:
        return arm_terms(robot, q)

    def step(self, robot, gains, state: QPState, q, xi_dot_cmd, obstacles, mask, dt, arm=None):
        """One control period (the arguments of :meth:`jaxmobman.PaperController.step`)."""
        arm = self.measure(robot, q) if arm is None else arm
        xi = jnp.stack(end_effector_xy(q, arm))
        cols = jbar_columns(arm)
        ctx = make_context(robot, gains, q, obstacles, mask, arm)
        ind = cons.indicators(self.constraints, ctx)
        on, _ = cons.thresholds(self.constraints, gains)
        dampers = cons.input_bounds(self.constraints, ctx)

        # The paper's set-point filter, its K_f from the speed cap alone: no slowing for constraints.
        rows = weighted_pinv_rows(cols, gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)
        raw_speed = safe_norm(xi_dot_cmd)
        d = safe_div(xi_dot_cmd, raw_speed)
        rates = jnp.stack([r[0] * d[0] + r[1] * d[1] for r in rows])
        cap = jnp.minimum(gains.xi_dot_max, setpoint.speed_cap_from_rates(rates, robot.u_max, gains.speed_margin))
        zero = jnp.zeros_like(raw_speed)
        k_f = setpoint.speed_gain(
            raw_speed,
            cap,
            gains.alpha_max,
            gains.alpha_max,
            zero,
            gains.slow_alpha,
            gains.slow_potential,
            gains.speed_floor,
        )
        filt = setpoint.step(state.filter, xi_dot_cmd, k_f, gains.xi_ddot_max, gains.tau_min, dt)
        nu = filt.xi_dot_f + gains.W * (state.filter.xi_ref - xi)

        # Holistic's manipulability objective: the descent -K ∇ᵀP S of the default constraint's
        # potential (P_w, which depends on qb1, qb2 only).
        grad = project_inputs(self.constraints[-1].gradient(ctx), robot, arm)
        preferred = jnp.stack([zero if is_zero(g) else -gains.K[i] * g for i, g in enumerate(grad)])
        sol = solve_task_qp(robot, gains, cols, nu, preferred, dampers, state.u_prev, dt, self.iterations)
        active = engaged_constraint(ind, on)
        n = ind.shape[0]
        out = ControlOutput(
            u=sol.u,
            u_p=sol.u,
            u_red=jnp.zeros_like(sol.u),
            alpha=zero,
            alpha_scale=zero,
            u_ratio_raw=jnp.max(jnp.abs(sol.u) / robot.u_max),
            accel_ratio_raw=jnp.max(jnp.abs(sol.u - state.u_prev) / (robot.u_dot_max * dt)),
            active=active,
            beta=jnp.ones_like(zero),
            weights=jax.nn.one_hot(active, n, dtype=zero.dtype),
            potential=zero,
            potentials=jnp.zeros((n,), zero.dtype),
            indicators=ind,
            clearance=jnp.min(ctx.clearance),
            xi=xi,
            xi_ref=state.filter.xi_ref,
            xi_dot_f=filt.xi_dot_f,
            k_f=k_f,
            infeasible=sol.infeasible,
        )
        return QPState(filt, sol.u), out


@dataclasses.dataclass(frozen=True)
class PaperQP:
    r"""The paper's controller certified by the whole-body QP (``"paper-qp"``, see the module docstring).

    The paper's scheme keeps what only it has: the operator is slowed only in the directions that
    drive into a constraint (``directional_slowing``), and the redundancy goes round obstacles
    (the tangential component) rather than stopping short of them. The QP adds what only it has:
    every damper, rated speed and rated acceleration holds at every step, with the task kept as
    closely as they allow. The paper's own last guard on the command's change is off (the QP
    keeps the rated accelerations exactly, by moving the null space, not by slowing the task).

    Attributes:
      paper: the inner paper controller (its switches; ``acceleration_guard`` is ignored).
      iterations: interior-point iterations per step (static).
    """

    paper: PaperController = PaperController(acceleration_guard=False)  # noqa: RUF009 (frozen, hashable)
    iterations: int = boxqp.ITERATIONS

    def __post_init__(self):
        if not isinstance(self.paper, PaperController):
            raise ValueError(f"PaperQP.paper = {self.paper!r}: expected a PaperController")
        if self.paper.acceleration_guard:
            object.__setattr__(self, "paper", dataclasses.replace(self.paper, acceleration_guard=False))
        if not isinstance(self.iterations, int) or self.iterations < 1:
            raise ValueError(f"PaperQP.iterations = {self.iterations!r}: expected an integer >= 1")

    @property
    def constraints(self) -> tuple:
        return self.paper.constraints

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> ControllerState:
        return self.paper.init(robot, gains, q0, n_obstacles)

    def measure(self, robot: Robot, q: jax.Array) -> ArmTerms:
        return self.paper.measure(robot, q)

    def step(self, robot, gains, state: ControllerState, q, xi_dot_cmd, obstacles, mask, dt, arm=None):
        """One control period (the arguments of :meth:`jaxmobman.PaperController.step`)."""
        arm = self.measure(robot, q) if arm is None else arm
        law = self.paper.law_terms(robot, gains, state, q, xi_dot_cmd, obstacles, mask, dt, arm)
        paper_state, out = self.paper._finish(robot, gains, state, law, dt)
        preferred = out.u_p + out.alpha * out.u_red  # the paper's command before its guards
        nu = law.nu
        # The paper's damped bounds are the constraints' dampers (when its slowing is on, as by
        # default; otherwise they are computed here): the QP always enforces them.
        if self.paper.directional_slowing or self.paper.damped_alpha:
            dampers = Bounds(*law.bounds)
        else:
            dampers = cons.input_bounds(self.constraints, make_context(robot, gains, q, obstacles, mask, arm))
        sol = solve_task_qp(robot, gains, jbar_columns(arm), nu, preferred, dampers, state.u_prev, dt, self.iterations)
        out = out._replace(
            u=sol.u,
            u_ratio_raw=jnp.max(jnp.abs(sol.u) / robot.u_max),
            accel_ratio_raw=jnp.max(jnp.abs(sol.u - state.u_prev) / (robot.u_dot_max * dt)),
            infeasible=sol.infeasible,
        )
        return paper_state._replace(u_prev=sol.u), out
