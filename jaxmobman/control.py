r"""The reactive operational controller of the paper (sections 2.3, 3 and 4) as an init/step pair.

At each control period, with :math:`\bar J^\star = \bar J^\star_{M_x}` (Remark 1) and the filtered
set-point :math:`(\xi^*_f, \dot\xi^*_f)` (eqs. 4-5):

.. math::
   u_p = \bar J^\star\left(\dot\xi^*_f + W(\xi^*_f - \xi)\right), \qquad
   u_0 = -K\left(\nabla^T\mathcal P\, S\,(I - \bar J^\star \bar J)\right)^T + u_t, \qquad
   u_{red} = (I - \bar J^\star \bar J)\,u_0,

.. math::
   \alpha_{scale} = \min_i \frac{|u_{max,i}\,\mathrm{sign}(u_{red,i}) - u_{p,i}|}{|u_{red,i}|},\qquad
   \alpha = \min(\alpha_{scale}, \alpha_{max}), \qquad
   u = u_p + \alpha\,u_{red}.

:math:`\mathcal P` is the :math:`\beta^3` blend of the arbitrated potentials and :math:`u_t` the
obstacle's tangential component (:func:`tangential_command`). A last guard scales the whole of
``u`` down (direction kept) in the rare step where the feedback term alone would exceed a rated
speed; how often it acted is recorded, so the paper's mechanisms are judged without it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxmobman import arbitration, setpoint
from jaxmobman._util import (
    as_float_array,
    check_positive,
    is_concrete,
    ordered_sum,
    pytree_dataclass,
    require,
    safe_div,
    safe_norm,
)
from jaxmobman.kinematics import (
    ArmTerms,
    arm_terms,
    end_effector,
    end_effector_xy,
    input_matrix,
    jacobian_bar,
    jbar_columns,
    weighted_pinv,
    weighted_pinv_rows,
)
from jaxmobman.potentials import (
    MANIPULABILITY,
    N_CONSTRAINTS,
    OBSTACLE,
    PotentialParams,
    choose_tangent_sign,
    indicators,
    joint_limit_margin,
    obstacle_barrier,
    obstacle_geometry,
    potential_terms,
    potentials,
    tangential_direction,
)
from jaxmobman.robot import Robot

_GAIN_SHAPES: dict[str, tuple[int, ...]] = {
    "W": (2,),
    "K": (4,),
    "alpha_max": (),
    "Mx": (4,),
    "pinv_sigma_floor": (),
    "pinv_damping": (),
    "tangential_gain": (),
    "obstacle_influence": (),
    "obstacle_on": (),
    "obstacle_off": (),
    "joint_margin_on": (),
    "joint_margin_off": (),
    "manipulability_on": (),
    "manipulability_off": (),
    "transition_time": (),
    "xi_dot_max": (),
    "xi_ddot_max": (),
    "tau_min": (),
    "speed_margin": (),
    "slow_alpha": (),
    "slow_potential": (),
    "speed_floor": (),
}


@pytree_dataclass
class Gains:
    """Every tunable parameter of the controller, with the defaults used everywhere.

    Attributes:
      W: (2,) [1/s] diagonal of the operational feedback gain W (section 2.3), positive.
      K: (4,) diagonal of the redundancy gain K (section 3), positive (input units per unit
        potential gradient).
      alpha_max: () maximum scaling of the redundancy term (section 3), positive.
      Mx: (4,) diagonal of the weight :math:`M_x` of the pseudo-inverse (Remark 1), positive.
      pinv_sigma_floor: () weighted singular value of J̄ below which damping starts.
      pinv_damping: () damping of the pseudo-inverse at an exact singularity.
      tangential_gain: () size of the tangential component relative to the obstacle repulsion.
      obstacle_influence: () [m] clearance beyond which the obstacle potential is zero.
      obstacle_on, obstacle_off: () [m] clearance thresholds activating / deactivating the
        obstacle constraint (on < off <= influence).
      joint_margin_on, joint_margin_off: () [rad] distance-to-limit thresholds of the joint-limit
        constraints (on < off).
      manipulability_on, manipulability_off: () thresholds on w recorded for the manipulability
        constraint; it is the default constraint, active whenever no other is, so these only
        mark (in the trajectory's indicators) where the system is close to singular.
      transition_time: () [s] duration of a beta^3 transition between potentials.
      xi_dot_max: () [m/s] maximum operational speed of the filtered set-point.
      xi_ddot_max: () [m/s^2] maximum operational acceleration of the filtered set-point.
      tau_min: () [s] smallest time constant of the set-point filter.
      speed_margin: () in (0, 1]: fraction of u_max that the feed-forward of the set-point may
        use along its direction (the rest is left to feedback and redundancy).
      slow_alpha: () in (0, 1]: the operator is slowed when alpha < slow_alpha * alpha_max.
      slow_potential: () safety potential at which the operator's speed cap is halved.
      speed_floor: () in (0, 1]: smallest factor of the speed cap kept when alpha -> 0.

    Raises:
      ValueError: naming the field, the value and what was expected.
    """

    W: jax.Array = (4.0, 4.0)
    K: jax.Array = (1.0, 1.0, 1.0, 1.0)
    alpha_max: jax.Array = 1.0
    Mx: jax.Array = (1.0, 1.0, 1.0, 1.0)
    pinv_sigma_floor: jax.Array = 0.05
    pinv_damping: jax.Array = 0.05
    tangential_gain: jax.Array = 1.0
    obstacle_influence: jax.Array = 0.6
    obstacle_on: jax.Array = 0.35
    obstacle_off: jax.Array = 0.45
    joint_margin_on: jax.Array = 0.35
    joint_margin_off: jax.Array = 0.5
    manipulability_on: jax.Array = 0.05
    manipulability_off: jax.Array = 0.1
    transition_time: jax.Array = 0.5
    xi_dot_max: jax.Array = 0.4
    xi_ddot_max: jax.Array = 0.5
    tau_min: jax.Array = 0.05
    speed_margin: jax.Array = 0.8
    slow_alpha: jax.Array = 0.5
    slow_potential: jax.Array = 0.05
    speed_floor: jax.Array = 0.2

    def __post_init__(self):
        for name, shape in _GAIN_SHAPES.items():
            object.__setattr__(self, name, as_float_array("Gains", name, getattr(self, name), shape))
        for name in _GAIN_SHAPES:
            if name != "tangential_gain":
                check_positive("Gains", name, getattr(self, name))
        if is_concrete(self.tangential_gain):
            require("Gains", "tangential_gain", self.tangential_gain, float(self.tangential_gain) >= 0, ">= 0")
        for name in ("speed_margin", "slow_alpha", "speed_floor"):
            value = getattr(self, name)
            if is_concrete(value):
                require("Gains", name, value, float(value) <= 1.0, "a value in (0, 1]")
        pairs = [
            ("obstacle_on", "obstacle_off"),
            ("joint_margin_on", "joint_margin_off"),
            ("manipulability_on", "manipulability_off"),
        ]
        for on, off in pairs:
            a, b = getattr(self, on), getattr(self, off)
            if is_concrete(a) and is_concrete(b):
                require("Gains", on, a, float(a) < float(b), f"< {off} = {float(b)} (hysteresis)")
        if is_concrete(self.obstacle_off) and is_concrete(self.obstacle_influence):
            require(
                "Gains",
                "obstacle_off",
                self.obstacle_off,
                float(self.obstacle_off) <= float(self.obstacle_influence),
                f"<= obstacle_influence = {float(self.obstacle_influence)}",
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python view (floats and lists), the format of ``gains.json``."""
        return {name: np.asarray(getattr(self, name)).tolist() for name in _GAIN_SHAPES}

    @classmethod
    def from_dict(cls, data: Any, source: str = "gains") -> Gains:
        """Build from a mapping holding every field (as written by :meth:`to_dict`).

        Raises:
          ValueError: for a non-mapping, missing or unknown keys, or any invalid value.
        """
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a JSON object of gains, got {type(data).__name__}")
        missing = [k for k in _GAIN_SHAPES if k not in data]
        unknown = [k for k in data if k not in _GAIN_SHAPES]
        if missing:
            raise ValueError(f"{source}: missing gains {missing}; expected every key of {list(_GAIN_SHAPES)}")
        if unknown:
            raise ValueError(f"{source}: unknown gains {unknown}; expected only {list(_GAIN_SHAPES)}")
        try:
            return cls(**data)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path) -> Gains:
        """Read a ``gains.json`` file; errors name the file and the offending key."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: gains file not found") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        return cls.from_dict(data, source=str(path))

    def potential_params(self) -> PotentialParams:
        return PotentialParams(self.obstacle_influence)

    def thresholds(self) -> tuple[jax.Array, jax.Array]:
        """Activation and deactivation thresholds (C,) in the order of the constraints."""
        on = jnp.stack([self.obstacle_on, self.joint_margin_on, self.joint_margin_on, self.manipulability_on])
        off = jnp.stack([self.obstacle_off, self.joint_margin_off, self.joint_margin_off, self.manipulability_off])
        return on, off


class ControllerState(NamedTuple):
    """Controller memory between control periods."""

    filter: setpoint.FilterState  # set-point filter
    arbitration: arbitration.ArbitrationState  # active constraint and transition
    alpha: jax.Array  # () alpha of the previous step (feeds K_f)
    tangent_sign: jax.Array  # (K,) side chosen to go round each obstacle, +1 or -1


class ControlOutput(NamedTuple):
    """What one control step computed (all at the step's measured configuration)."""

    u: jax.Array  # (4,) command sent to the actuators [rad/s, rad/s, m/s, rad/s]
    u_p: jax.Array  # (4,) operational term
    u_red: jax.Array  # (4,) redundancy (null-space) term before alpha scaling
    alpha: jax.Array  # () redundancy scaling
    alpha_scale: jax.Array  # () largest scaling that keeps u within u_max (UNBOUNDED if none)
    u_ratio_raw: jax.Array  # () max_i |u_i| / u_max_i before the last guard
    active: jax.Array  # () int32 active constraint
    beta: jax.Array  # () transition progress
    weights: jax.Array  # (C,) blend weights of the potentials
    potential: jax.Array  # () blended potential P(t)
    potentials: jax.Array  # (C,) every potential P_i(q)
    indicators: jax.Array  # (C,) every indicator
    xi: jax.Array  # (2,) end-effector position [m]
    xi_ref: jax.Array  # (2,) filtered position set-point xi*_f [m]
    xi_dot_f: jax.Array  # (2,) filtered velocity set-point [m/s]
    k_f: jax.Array  # () filter gain K_f


#: alpha_scale when no input bounds the redundancy term (u_red = 0).
UNBOUNDED = 1e9


def alpha_scale(u_p: jax.Array, u_red: jax.Array, u_max: jax.Array) -> jax.Array:
    r"""Largest :math:`\alpha \ge 0` with :math:`|u_p + \alpha u_{red}| \le u_{max}` componentwise.

    Per input, :math:`(u_{max,i}\,\mathrm{sign}(u_{red,i}) - u_{p,i})/u_{red,i}`: the paper's ratio
    of absolute values wherever :math:`|u_{p,i}| \le u_{max,i}`, and 0 (no redundancy) where the
    operational term alone already exceeds the limit in the direction of :math:`u_{red,i}`.
    Inputs with :math:`u_{red,i} = 0` impose no bound; with no bound at all the result is
    :data:`UNBOUNDED` (1e9, finite so trajectories stay free of Inf).
    """
    moving = jnp.abs(u_red) > 1e-12
    room = u_max * jnp.sign(u_red) - u_p
    ratio = jnp.where(moving, jnp.maximum(room / jnp.where(moving, u_red, 1.0), 0.0), UNBOUNDED)
    return jnp.minimum(jnp.min(ratio), UNBOUNDED)


def platform_tangent_input(v_t: jax.Array, heading: jax.Array, length: jax.Array) -> jax.Array:
    r"""Inputs (4,) that steer the platform along the planar tangential field ``v_t`` (2,).

    A differential-drive platform cannot move sideways, so the tangential motion is asked of it the
    way a unicycle follows a velocity: drive along the heading h with :math:`v = h \cdot v_t` and
    turn towards :math:`v_t` with :math:`\omega = (h \times v_t)/\ell` (``length`` :math:`\ell`
    [m], the platform radius). The arm inputs are left at 0; the null-space projection adds the
    arm motion that keeps the end-effector on its task.
    """
    zero = jnp.zeros_like(v_t[0])
    cross = heading[0] * v_t[1] - heading[1] * v_t[0]
    return jnp.stack([zero, zero, heading @ v_t, cross / length])


def tangential_command(grad_n: jax.Array, u_t: jax.Array, k: jax.Array, gain: jax.Array) -> jax.Array:
    r"""Tangential component of :math:`u_0` (4,), neutral for the blended potential to first order.

    ``u_t`` (4,) steers the platform along the tangent of the obstacles' level sets
    (:func:`platform_tangent_input` of :math:`\sum_k |\varphi'(c_k)|\,t_k`); it is scaled by
    ``gain`` and K. Its part along :math:`K g^T`, :math:`g = \nabla^T\mathcal P S (I - \bar
    J^\star\bar J)`, which would change :math:`\mathcal P` to first order, is removed, so the
    redundancy term still never increases the active potential (:math:`g\,u_t = 0` after
    removal) and the repulsion alone decides how fast P falls.
    """
    u_t = gain * k * u_t
    kg = k * grad_n
    return u_t - safe_div(grad_n @ u_t, grad_n @ kg, 1e-20) * kg


@dataclasses.dataclass(frozen=True)
class PaperController:
    """The controller of Padois, Fourquet & Chiron (2006) as a pure ``init``/``step`` pair.

    Attributes:
      priority: constraint indices (see :data:`jaxmobman.potentials.CONSTRAINTS`), highest
        priority first. Static: a different order compiles a different controller.
      switch_temperature: None (default) for the exact arbitration; a positive temperature gives
        the discrete choice of the active constraint a straight-through soft gradient (forward
        values unchanged; see :mod:`jaxmobman.arbitration`). Used by gain tuning.
    """

    priority: tuple[int, ...] = arbitration.DEFAULT_PRIORITY
    switch_temperature: float | None = None

    def __post_init__(self):
        if sorted(self.priority) != list(range(N_CONSTRAINTS)):
            raise ValueError(
                f"PaperController.priority = {self.priority}: expected a permutation of {tuple(range(N_CONSTRAINTS))}"
            )
        if self.switch_temperature is not None and not self.switch_temperature > 0:
            raise ValueError(
                f"PaperController.switch_temperature = {self.switch_temperature!r}: expected None or a number > 0"
            )

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> ControllerState:
        """Controller state at rest for the initial configuration ``q0`` (7,)."""
        del gains
        dtype = q0.dtype
        return ControllerState(
            filter=setpoint.init(end_effector(robot, q0)),
            arbitration=arbitration.init(dtype),
            alpha=jnp.zeros((), dtype),
            tangent_sign=jnp.ones((n_obstacles,), dtype),
        )

    def measure(self, robot: Robot, q: jax.Array) -> ArmTerms:
        """The trigonometric terms of ``q`` (7,) the step needs (:func:`~jaxmobman.kinematics.arm_terms`)."""
        return arm_terms(robot, q)

    def step(
        self,
        robot: Robot,
        gains: Gains,
        state: ControllerState,
        q: jax.Array,
        xi_dot_cmd: jax.Array,
        obstacles: jax.Array,
        mask: jax.Array,
        dt: float,
        arm: ArmTerms | None = None,
    ) -> tuple[ControllerState, ControlOutput]:
        """One control period.

        Args:
          q: (7,) measured configuration.
          xi_dot_cmd: (2,) [m/s] operator's velocity set-point, world frame.
          obstacles: (K, 2) [m] point obstacles; mask: (K,) bool, which of them exist.
          dt: control period [s].
          arm: :meth:`measure` of ``q`` when the caller has it already. The rollout computes it
            at the end of the previous step and carries it, so every sine and cosine of the
            step is evaluated once: XLA on CPU otherwise recomputes them inside every fused
            loop that reads them (several times per step).

        This is the fast form: every small vector and matrix (J̄, J̄*, I - J̄*J̄, ∇P S) is written
        out as its scalar entries, and ∇P is derived by hand
        (:func:`~jaxmobman.potentials.potential_terms`), so ``vmap`` over scenarios gives
        elementwise operations over the batch that XLA fuses into a few vectorised loops.
        :class:`ReferenceController` is the same law written with matrices and autodiff; the
        tests check that both give the same trajectories.
        """
        arm = self.measure(robot, q) if arm is None else arm
        xi = jnp.stack(end_effector_xy(q, arm))
        cols = jbar_columns(arm)  # J̄, by columns
        rows = weighted_pinv_rows(cols, gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)  # J̄*, by rows
        null = [
            [float(i == j) - (rows[i][0] * cols[j][0] + rows[i][1] * cols[j][1]) for j in range(4)] for i in range(4)
        ]

        terms = potential_terms(robot, q, arm, obstacles, mask, gains.potential_params())
        margin = joint_limit_margin(robot, q)
        ind = jnp.stack([jnp.min(terms.clearance), margin[0], margin[1], terms.manipulability])
        arb, weights = self._arbitrate(gains, state, ind, dt)
        w_obs, w_j1, w_j2, w_m = (weights[i] for i in range(N_CONSTRAINTS))
        p_all = terms.values
        potential = w_obs * p_all[0] + w_j1 * p_all[1] + w_j2 * p_all[2] + w_m * p_all[3]
        safety = potential - w_m * p_all[MANIPULABILITY]

        # Set-point filter (eqs. 4-5); the speed cap needs J̄* d along the operator's direction.
        raw_speed = safe_norm(xi_dot_cmd)
        d = safe_div(xi_dot_cmd, raw_speed)
        rates = jnp.stack([r[0] * d[0] + r[1] * d[1] for r in rows])
        filt, k_f = self._set_point(robot, gains, state, xi_dot_cmd, raw_speed, rates, safety, dt)
        xi_ref = state.filter.xi_ref
        xi_dot_f = filt.xi_dot_f

        # Operational term (section 2.3): u_p = J̄* (xi_dot_f + W (xi_ref - xi)).
        e = xi_dot_f + gains.W * (xi_ref - xi)
        u_p = jnp.stack([r[0] * e[0] + r[1] * e[1] for r in rows])

        # Redundancy term (section 3): grad_n = ∇ᵀP S (I - J̄*J̄); ∇P has no theta or wheel part,
        # so ∇ᵀP S = [dP/dqb1, dP/dqb2, heading . dP/dp, 0].
        gs = (
            w_j1 * terms.d_joint[0] + w_m * terms.d_manipulability[0],
            w_j2 * terms.d_joint[1] + w_m * terms.d_manipulability[1],
            w_obs * (terms.d_obstacle[0] * arm.c + terms.d_obstacle[1] * arm.s),
        )
        grad_n = jnp.stack([gs[0] * null[0][j] + gs[1] * null[1][j] + gs[2] * null[2][j] for j in range(4)])

        # Tangential component: sum_k |phi'(c_k)| t_k, t_k = s_k rot90(n_k), signs frozen inside.
        speed_f = safe_norm(xi_dot_f)
        tx = jnp.where(speed_f > 1e-3, xi_dot_f[0], arm.c)
        ty = jnp.where(speed_f > 1e-3, xi_dot_f[1], arm.s)
        fresh = jnp.where(terms.normal_x * ty - terms.normal_y * tx >= 0.0, 1.0, -1.0)  # choose_tangent_sign
        sign = jnp.where(terms.clearance < gains.obstacle_influence, state.tangent_sign, fresh)
        push = jnp.abs(terms.slope) * sign
        vtx = w_obs * ordered_sum(-push * terms.normal_y)
        vty = w_obs * ordered_sum(push * terms.normal_x)
        zero = jnp.zeros_like(vtx)
        u_t = jnp.stack([zero, zero, arm.c * vtx + arm.s * vty, (arm.c * vty - arm.s * vtx) / robot.platform_radius])
        u0 = -gains.K * grad_n + tangential_command(grad_n, u_t, gains.K, gains.tangential_gain)
        u_red = jnp.stack([sum(null[i][j] * u0[j] for j in range(4)) for i in range(4)])

        return self._finish(robot, gains, state, filt, arb, weights, sign, u_p, u_red, k_f, p_all, potential, ind, xi)

    # Pieces shared by the fast and the reference forms ------------------------------------------

    def _arbitrate(self, gains: Gains, state: ControllerState, ind: jax.Array, dt: float):
        on, off = gains.thresholds()
        arb = arbitration.step(
            state.arbitration, ind, on, off, dt, gains.transition_time, self.priority, self.switch_temperature
        )
        return arb, arbitration.blend_weights(arb)

    @staticmethod
    def _set_point(robot, gains, state, xi_dot_cmd, raw_speed, rates, safety, dt):
        """The filter gain K_f (from the speed cap along J̄* d, alpha, the safety potential) and eqs. 4-5."""
        cap = jnp.minimum(gains.xi_dot_max, setpoint.speed_cap_from_rates(rates, robot.u_max, gains.speed_margin))
        k_f = setpoint.speed_gain(
            raw_speed,
            cap,
            state.alpha,
            gains.alpha_max,
            safety,
            gains.slow_alpha,
            gains.slow_potential,
            gains.speed_floor,
        )
        return setpoint.step(state.filter, xi_dot_cmd, k_f, gains.xi_ddot_max, gains.tau_min, dt), k_f

    @staticmethod
    def _finish(robot, gains, state, filt, arb, weights, sign, u_p, u_red, k_f, p_all, potential, ind, xi):
        """alpha scaling, the control law u = u_p + alpha u_red, the last guard, and the outputs."""
        a_scale = alpha_scale(u_p, u_red, robot.u_max)
        alpha = jnp.minimum(a_scale, gains.alpha_max)
        # The control law of section 3: eq. 3 (redundant_solution) with u0 scaled by alpha, from the
        # two terms already computed, so the limits alpha_scale guarantees hold exactly for u.
        u = u_p + alpha * u_red
        ratio = jnp.max(jnp.abs(u) / robot.u_max)
        u_sent = u / jnp.maximum(ratio, 1.0)
        new_state = ControllerState(filter=filt, arbitration=arb, alpha=alpha, tangent_sign=sign)
        out = ControlOutput(
            u=u_sent,
            u_p=u_p,
            u_red=u_red,
            alpha=alpha,
            alpha_scale=a_scale,
            u_ratio_raw=ratio,
            active=arb.active,
            beta=arb.beta,
            weights=weights,
            potential=potential,
            potentials=p_all,
            indicators=ind,
            xi=xi,
            xi_ref=state.filter.xi_ref,
            xi_dot_f=filt.xi_dot_f,
            k_f=k_f,
        )
        return new_state, out


@dataclasses.dataclass(frozen=True)
class ReferenceController(PaperController):
    """The same controller as :class:`PaperController`, written the way the paper writes it.

    Matrices (J̄ (2, 4), J̄* (4, 2), S (7, 4), I - J̄*J̄ (4, 4)) and ∇P by ``jax.value_and_grad``
    of :func:`~jaxmobman.potentials.potentials`. Slower under ``vmap`` on CPU (tiny matrices
    innermost); it is kept as the readable reference the fast form is tested against, and
    accepts a full (4, 4) ``Mx`` through :func:`~jaxmobman.kinematics.weighted_pinv`.
    """

    def step(
        self,
        robot: Robot,
        gains: Gains,
        state: ControllerState,
        q: jax.Array,
        xi_dot_cmd: jax.Array,
        obstacles: jax.Array,
        mask: jax.Array,
        dt: float,
        arm: ArmTerms | None = None,
    ) -> tuple[ControllerState, ControlOutput]:
        """One control period (same arguments and results as :meth:`PaperController.step`)."""
        del arm  # recomputed from q by the matrix functions
        xi = end_effector(robot, q)
        jbar = jacobian_bar(robot, q)  # (2, 4)
        jstar = weighted_pinv(jbar, gains.Mx, gains.pinv_sigma_floor, gains.pinv_damping)  # (4, 2)
        null = jnp.eye(4, dtype=q.dtype) - jstar @ jbar  # (4, 4) I - J* J̄
        s_mat = input_matrix(robot, q)  # (7, 4)

        # Arbitration on the indicators, then the beta^3 blend of the potentials.
        pparams = gains.potential_params()
        geom = obstacle_geometry(robot, q, obstacles, mask)
        ind = indicators(robot, q, geom.clearance)  # (C,)
        arb, weights = self._arbitrate(gains, state, ind, dt)

        def blended(qq):
            p = potentials(robot, qq, obstacles, mask, pparams)
            return weights @ p, p

        (potential, p_all), grad_p = jax.value_and_grad(blended, has_aux=True)(q)  # grad_p (7,)
        safety = weights @ p_all - weights[MANIPULABILITY] * p_all[MANIPULABILITY]

        # Set-point filter (eqs. 4-5) with K_f from the speed cap, alpha and the safety potential.
        raw_speed = safe_norm(xi_dot_cmd)
        direction = safe_div(xi_dot_cmd, raw_speed)
        filt, k_f = self._set_point(robot, gains, state, xi_dot_cmd, raw_speed, jstar @ direction, safety, dt)

        # Operational term (section 2.3).
        u_p = jstar @ (filt.xi_dot_f + gains.W * (state.filter.xi_ref - xi))

        # Redundancy term (section 3): gradient projection plus the obstacle's tangential part.
        grad_n = (grad_p @ s_mat) @ null  # (4,)  ∇ᵀP S (I - J*J̄)
        heading = s_mat[2:4, 2]
        travel = jnp.where(safe_norm(filt.xi_dot_f) > 1e-3, filt.xi_dot_f, heading)
        inside = geom.clearance < gains.obstacle_influence
        sign = jnp.where(inside, state.tangent_sign, choose_tangent_sign(geom.normal, travel))
        dphi = jax.jvp(
            lambda c: obstacle_barrier(c, gains.obstacle_influence),
            (geom.clearance,),
            (jnp.ones_like(geom.clearance),),
        )[1]  # (K,) dφ/dc
        v_t = weights[OBSTACLE] * (jnp.abs(dphi) @ tangential_direction(geom.normal, sign))  # (2,) world
        u_t = platform_tangent_input(v_t, heading, robot.platform_radius)  # (4,)
        u0 = -gains.K * grad_n + tangential_command(grad_n, u_t, gains.K, gains.tangential_gain)
        u_red = null @ u0

        return self._finish(robot, gains, state, filt, arb, weights, sign, u_p, u_red, k_f, p_all, potential, ind, xi)
