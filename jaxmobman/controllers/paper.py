r"""The controller of Padois, Fourquet & Chiron (2006) as an init/step pair: :class:`PaperController`
(``"paper"``, and ``"paper-2006"`` with every switch of :data:`FIXES` off) and its matrix form
:class:`ReferenceController`.

Its gains, states and the equations it is made of (:func:`~jaxmobman.model.law.alpha_scale`,
:func:`~jaxmobman.model.law.tangential_command`, :func:`~jaxmobman.model.law.acceleration_alpha`)
are in :mod:`jaxmobman.model.law`; the constraints it arbitrates in :mod:`jaxmobman.constraints`;
the two linear-algebra forms its law is written in, once, in :mod:`jaxmobman.model.linalg`.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from jaxmobman import constraints
from jaxmobman.constraints import (
    Context,
    JointLimitConstraint,
    ManipulabilityConstraint,
    ObstacleConstraint,
    make_context,
)
from jaxmobman.controllers.state import ControllerState, ControlOutput, LawTerms
from jaxmobman.core.fences import cotangent_fence
from jaxmobman.core.numerics import ordered_sum, safe_div, safe_norm
from jaxmobman.model import arbitration, linalg, setpoint
from jaxmobman.model.gains import Gains
from jaxmobman.model.kinematics import ArmTerms, arm_terms, end_effector, end_effector_xy
from jaxmobman.model.law import acceleration_alpha, alpha_scale, platform_tangent_input, tangential_command
from jaxmobman.model.linalg import add
from jaxmobman.model.robot import Robot

#: The named improvements on the 2006 form, each a boolean field of :class:`PaperController`.
FIXES = (
    "joint_barrier",
    "directional_slowing",
    "damped_alpha",
    "regularised_tangent",
    "soft_start",
    "rated_acceleration",
    "acceleration_guard",
    "arm_manipulability",
)


@dataclasses.dataclass(frozen=True)
class PaperController:
    r"""The controller of Padois, Fourquet & Chiron (2006) as a pure ``init``/``step`` pair.

    Every choice the paper leaves open that decides how well the constraints are kept is a named
    switch (:data:`FIXES`), all on by default; :meth:`original` turns them all off, the 2006 form
    as this package first implemented it. Each is static (a change compiles another controller).

    Attributes:
      priority: indices into :attr:`constraints`, highest priority first; None (default) for
        their order (obstacle, the joint limits, any ``extra_constraints``, manipulability).
        Static: a different order compiles a different controller.
      extra_constraints: a user's constraints (:class:`~jaxmobman.constraints.Constraint`, with
        potential and gradient), arbitrated with the paper's four: they come after the joint
        limits and before manipulability, which stays the default constraint (last).
      switch_temperature: None (default) for the exact arbitration; a positive temperature gives
        the discrete choice of the active constraint a straight-through soft gradient (forward
        values unchanged; see :mod:`jaxmobman.model.arbitration`). Used by gain tuning.
      joint_barrier: the C² joint-limit barrier
        (:func:`~jaxmobman.constraints.reference.joint_limit_barrier`) instead of the bowl
        :math:`s^2/\max(1 - s^2, 0.05)`, whose gradient jumps 20-fold 0.063 rad from the limit.
      directional_slowing: the set-point filter bounds the part of the operator's motion that
        drives the platform towards an obstacle or a joint towards its limit by the damped rated
        speeds of :meth:`input_bounds`, which fall linearly from the activation threshold to 0 at
        ``obstacle_stop`` / ``joint_stop`` (:meth:`slow_towards_constraints`), and :math:`K_f` keeps
        only the :math:`\alpha` slowing (with its floor). Off: :math:`K_f` also falls with the
        safety potential, but never below ``speed_floor`` of the cap, so the operator can push
        the platform into an obstacle.
      damped_alpha: :math:`\alpha_{scale}` keeps :math:`u_p + \alpha u_{red}` within the damped
        rated speeds of :meth:`input_bounds` rather than :math:`\pm u_{max}`, so the redundancy
        spent on one constraint never drives the platform into an obstacle or a joint past its
        limit (the paper's scheme has one active constraint; this keeps the others).
      regularised_tangent: the tangential component with ``tangent_eps``
        (:func:`tangential_command`), continuous and bounded as g -> 0.
      soft_start: start from rest with a :math:`\beta^3` transition from a zero potential to the
        manipulability potential, instead of with the manipulability potential fully on.
      rated_acceleration: bound the redundancy scaling so that the command respects the rated
        accelerations (:func:`acceleration_alpha`); an addition to the paper's mechanisms.
      acceleration_guard: a last guard on the command's change, as the speed guard is on its
        size: when :math:`u - u^-` would break a rated acceleration it is scaled down (direction
        kept), so the sent command always respects them. It acts where ``rated_acceleration``
        cannot, when the operational term itself changes too fast (fast arm motion changing
        :math:`\bar J^\star`); the end-effector then falls behind for a step and the feedback
        term catches up. How often it acts is recorded (``accel_guard_fraction``).
      arm_manipulability: the manipulability indicator :math:`\min(w, |w_b|)`, which sees the
        arm's own singularity (:func:`~jaxmobman.constraints.reference.manipulability_indicator`). Manipulability is
        the default constraint, active whenever no other is, so its indicator changes no command:
        it makes the recorded indicators (and a study of how close to singular the system runs)
        honest.
    """

    priority: tuple[int, ...] | None = None
    switch_temperature: float | None = None
    joint_barrier: bool = True
    directional_slowing: bool = True
    damped_alpha: bool = True
    regularised_tangent: bool = True
    soft_start: bool = True
    rated_acceleration: bool = True
    acceleration_guard: bool = True
    arm_manipulability: bool = True
    extra_constraints: tuple = ()

    #: The linear-algebra form :meth:`law_terms` is computed in (:mod:`jaxmobman.model.linalg`).
    form: ClassVar = linalg.SCALAR

    @classmethod
    def original(cls, **changes) -> PaperController:
        """The 2006 form with this package's first choices: every switch of :data:`FIXES` off
        (``changes`` may turn some back on, or set the other fields)."""
        return cls(**{**dict.fromkeys(FIXES, False), **changes})

    def fixes(self) -> dict[str, bool]:
        """Each switch of :data:`FIXES` and whether it is on."""
        return {name: getattr(self, name) for name in FIXES}

    def __post_init__(self):
        if not isinstance(self.extra_constraints, tuple):
            raise ValueError(
                f"PaperController.extra_constraints = {self.extra_constraints!r}: expected a tuple of constraints"
            )
        if isinstance(self.priority, list):
            object.__setattr__(self, "priority", tuple(self.priority))
        constraints.check("PaperController", self.constraints)
        n = len(self.constraints)
        if self.priority is not None:
            if not isinstance(self.priority, tuple) or sorted(self.priority) != list(range(n)):
                raise ValueError(
                    f"PaperController.priority = {self.priority!r}: expected None or a permutation of "
                    f"{tuple(range(n))} (indices into the {n} constraints {list(constraints.names(self.constraints))})"
                )
        if self.switch_temperature is not None and not self.switch_temperature > 0:
            raise ValueError(
                f"PaperController.switch_temperature = {self.switch_temperature!r}: expected None or a number > 0"
            )
        for name in FIXES:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PaperController.{name} = {getattr(self, name)!r}: expected True or False")

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> ControllerState:
        """Controller state at rest for the initial configuration ``q0`` (7,)."""
        del gains
        dtype = q0.dtype
        return ControllerState(
            filter=setpoint.init(end_effector(robot, q0)),
            arbitration=arbitration.init(dtype, soft_start=self.soft_start, n=len(self.constraints)),
            alpha=jnp.zeros((), dtype),
            tangent_sign=jnp.ones((n_obstacles,), dtype),
            u_prev=jnp.zeros((4,), dtype),
        )

    def measure(self, robot: Robot, q: jax.Array) -> ArmTerms:
        """The trigonometric terms of ``q`` (7,) the step needs (:func:`~jaxmobman.model.kinematics.arm_terms`)."""
        return arm_terms(robot, self.form.configuration(q))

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

        :meth:`law_terms` computes the paper's terms, :meth:`_finish` the alpha scaling and the
        control law.
        """
        law = self.law_terms(robot, gains, state, q, xi_dot_cmd, obstacles, mask, dt, arm)
        return self._finish(robot, gains, state, law, dt)

    def law_terms(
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
    ) -> LawTerms:
        """Everything one control period computes before the alpha scaling (see :meth:`step`).

        The paper's terms are written here once, on the operations of the controller's
        linear-algebra ``form`` (:mod:`jaxmobman.model.linalg`): :data:`~jaxmobman.model.linalg.SCALAR` for
        this class (every small matrix as its scalar entries and every gradient derived by hand,
        so ``vmap`` over scenarios gives elementwise operations XLA fuses into a few vectorised
        loops), :data:`~jaxmobman.model.linalg.MATRIX` for :class:`ReferenceController` (matrices and
        ``jax.jacobian``); the tests check that both give the same trajectories.
        """
        form = self.form
        q = form.configuration(q)
        arm = self.measure(robot, q) if arm is None else arm
        xi = jnp.stack(end_effector_xy(q, arm))
        _, jstar, null = form.pseudo_inverse(robot, gains, q, arm)  # J̄* (Remark 1), I - J̄*J̄
        rows = form.rows(jstar)

        # Arbitration on the indicators (section 3), then the beta^3 blend of the potentials.
        items = self.constraints
        ctx = make_context(robot, gains, q, obstacles, mask, arm)
        ind = constraints.indicators(items, ctx)
        arb, weights = self._arbitrate(gains, state, ind, dt)
        p_all = constraints.potentials(items, ctx)
        default = len(items) - 1
        potential = add(*(weights[i] * p_all[i] for i in range(len(items))))
        safety = potential - weights[default] * p_all[default]

        # Set-point filter (eqs. 4-5); the speed cap needs J̄* d along the operator's direction.
        bounds = self.input_bounds(ctx)
        cmd = self.slow_towards_constraints(robot, gains, xi_dot_cmd, rows, bounds)
        raw_speed = safe_norm(cmd)
        rates = form.matvec(jstar, safe_div(cmd, raw_speed))
        filt, k_f = self._set_point(robot, gains, state, cmd, raw_speed, rates, safety, dt, rows, bounds)

        # Operational term (section 2.3): u_p = J̄* (xi_dot_f + W (xi_ref - xi)).
        nu = filt.xi_dot_f + gains.W * (state.filter.xi_ref - xi)
        u_p = form.matvec(jstar, nu)

        # Redundancy term (section 3): grad_n = ∇ᵀP S (I - J̄*J̄), P the blend of the potentials.
        def context_at(qq, arm_qq):
            return make_context(robot, gains, qq, obstacles, mask, arm_qq)

        grads = form.input_gradients(items, ctx, context_at)
        grad_n = form.vecmat(form.blend(weights, grads), null)

        # The obstacle's tangential component, and u_red = (I - J̄*J̄) u0.
        u_t, sign = self._tangential_input(robot, gains, state, ctx, weights, filt.xi_dot_f)
        # Fenced, its inputs and its result (core.fences.cotangent_fence): in reverse mode XLA otherwise
        # recomputes their cotangents in every kernel of the projection that reads them.
        u_tan = tangential_command(
            *cotangent_fence((grad_n, u_t)), gains.K, gains.tangential_gain, self._tangent_eps(gains)
        )
        u0 = -gains.K * grad_n + cotangent_fence(u_tan)
        u_red = form.matvec(null, u0)

        return LawTerms(
            filter=filt,
            arbitration=arb,
            weights=weights,
            tangent_sign=sign,
            u_p=u_p,
            u_red=u_red,
            k_f=k_f,
            potentials=p_all,
            potential=potential,
            indicators=ind,
            clearance=jnp.min(ctx.clearance),
            xi=xi,
            bounds=bounds,
            nu=nu,
        )

    def _tangential_input(self, robot, gains, state, ctx: Context, weights, xi_dot_f):
        r"""``(u_t, sign)``: the inputs (4,) that steer the platform along
        :math:`w_{obs}\sum_k |\varphi'(c_k)|\,t_k`, :math:`t_k = s_k\,\mathrm{rot}_{90}(n_k)`
        (:func:`platform_tangent_input`), and the sides :math:`s_k` (K,): chosen along the travel
        (:func:`~jaxmobman.constraints.reference.choose_tangent_sign`) outside an obstacle's influence,
        frozen inside it. Zero with no obstacle constraint."""
        index = self._obstacle_index()
        if index is None:
            zero = jnp.zeros_like(ctx.q[0])
            return jnp.stack([zero] * 4), state.tangent_sign
        arm = ctx.arm
        speed_f = safe_norm(xi_dot_f)
        tx = jnp.where(speed_f > 1e-3, xi_dot_f[0], arm.c)
        ty = jnp.where(speed_f > 1e-3, xi_dot_f[1], arm.s)
        fresh = jnp.where(ctx.normal_x * ty - ctx.normal_y * tx >= 0.0, 1.0, -1.0)  # choose_tangent_sign
        sign = jnp.where(ctx.clearance < gains.obstacle_influence, state.tangent_sign, fresh)
        push = jnp.abs(self.constraints[index].slopes(ctx)) * sign
        w_obs = weights[index]
        v_t = (w_obs * ordered_sum(-push * ctx.normal_y), w_obs * ordered_sum(push * ctx.normal_x))
        return platform_tangent_input(v_t, (arm.c, arm.s), robot.platform_radius), sign

    # Pieces shared by the fast and the reference forms ------------------------------------------

    def _tangent_eps(self, gains: Gains) -> jax.Array | float:
        return gains.tangent_eps if self.regularised_tangent else 0.0

    @property
    def constraints(self) -> tuple:
        """The constraints in arbitration order: the paper's four
        (:data:`jaxmobman.constraints.names.CONSTRAINTS`), the joint-limit potentials as ``joint_barrier``
        and the manipulability indicator as ``arm_manipulability`` select, with
        ``extra_constraints`` before manipulability (the default constraint, last)."""
        return (
            ObstacleConstraint(),
            JointLimitConstraint(0, barrier=self.joint_barrier),
            JointLimitConstraint(1, barrier=self.joint_barrier),
            *self.extra_constraints,
            ManipulabilityConstraint(arm=self.arm_manipulability),
        )

    @property
    def priority_order(self) -> tuple[int, ...]:
        """``priority``, or the constraints' order when it is None: indices, highest first."""
        return tuple(range(len(self.constraints))) if self.priority is None else self.priority

    def _obstacle_index(self) -> int | None:
        """Index of the obstacle constraint (whose tangential component the law adds), or None."""
        found = [i for i, c in enumerate(self.constraints) if isinstance(c, ObstacleConstraint)]
        return found[0] if found else None

    def input_bounds(self, ctx: Context) -> tuple[jax.Array, jax.Array]:
        r"""The rated speeds damped by the safety constraints: ``(u_lower, u_upper)``, each (4,).

        The intersection of the constraints' velocity dampers
        (:meth:`~jaxmobman.constraints.ObstacleConstraint.damper`,
        :meth:`~jaxmobman.constraints.JointLimitConstraint.damper`): each input that approaches a
        safety constraint has its rated speed in that direction fall linearly from the activation
        threshold to 0 at ``obstacle_stop`` / ``joint_stop``.

        These are the velocity dampers of whole-body QP controllers, given to the paper's two
        mechanisms: the set-point filter (``directional_slowing``) and the :math:`\alpha` scaling
        (``damped_alpha``). With neither on they are never computed; the result is then
        :math:`\pm u_{max}`.
        """
        if not (self.directional_slowing or self.damped_alpha):
            return -ctx.robot.u_max, ctx.robot.u_max
        return tuple(constraints.input_bounds(self.constraints, ctx))

    def slow_towards_constraints(
        self, robot: Robot, gains: Gains, cmd: jax.Array, rows, bounds, scale: bool = True
    ) -> jax.Array:
        r"""A velocity set-point (2,) whose operational rates respect the damped rated speeds.

        ``rows``: the four rows of :math:`\bar J^\star` as (x, y) pairs; ``bounds`` from
        :meth:`input_bounds`. For v and each arm joint in turn, the rate
        :math:`\rho_i = r_i \cdot \dot\xi^*` the set-point asks of the input is (with ``scale``)
        multiplied by the share of its rated speed the constraint leaves in that direction,
        :math:`u^+_i/u_{max,i}` for :math:`\rho_i > 0` and :math:`|u^-_i|/u_{max,i}` for
        :math:`\rho_i < 0` (the paper's slowing of the operational movement as the potential
        rises, on the offending component alone), then clipped into ``speed_margin`` times the
        bounds (:func:`~jaxmobman.model.setpoint.set_rate`). So the part of the operator's motion that
        drives into a safety constraint falls from the activation threshold and is zero at the
        stop margin, with no floor, while the motion along the obstacle and away from it keeps
        its full speed. The identity when ``directional_slowing`` is off.
        """
        if not self.directional_slowing:
            return cmd
        lower, upper = gains.speed_margin * bounds[0], gains.speed_margin * bounds[1]
        out = (cmd[0], cmd[1])
        for i in (2, 0, 1):
            share_hi, share_lo = bounds[1][i] / robot.u_max[i], -bounds[0][i] / robot.u_max[i]

            def new_rate(rho, i=i, share_hi=share_hi, share_lo=share_lo):
                if scale:
                    rho = rho * jnp.where(rho > 0.0, share_hi, share_lo)
                return jnp.clip(rho, lower[i], upper[i])

            out = setpoint.set_rate(out, rows[i], new_rate)
        return jnp.stack(out)

    def _arbitrate(self, gains: Gains, state: ControllerState, ind: jax.Array, dt: float):
        on, off = constraints.thresholds(self.constraints, gains)
        arb = arbitration.step(
            state.arbitration, ind, on, off, dt, gains.transition_time, self.priority_order, self.switch_temperature
        )
        return arb, arbitration.blend_weights(arb)

    def _set_point(self, robot, gains, state, xi_dot_cmd, raw_speed, rates, safety, dt, rows, bounds):
        """The filter gain K_f (from the speed cap along J̄* d, alpha, the safety potential) and eqs. 4-5.

        With ``directional_slowing`` the safety constraints act on the set-point's direction
        (:meth:`slow_towards_constraints`), on the filter's input and on its output (which is its
        state: as the bounds tighten, the filtered set-point follows them rather than winding up),
        and K_f keeps only the alpha slowing."""
        cap = jnp.minimum(gains.xi_dot_max, setpoint.speed_cap_from_rates(rates, robot.u_max, gains.speed_margin))
        k_f = setpoint.speed_gain(
            raw_speed,
            cap,
            state.alpha,
            gains.alpha_max,
            jnp.zeros_like(safety) if self.directional_slowing else safety,
            gains.slow_alpha,
            gains.slow_potential,
            gains.speed_floor,
        )
        filt = setpoint.step(state.filter, xi_dot_cmd, k_f, gains.xi_ddot_max, gains.tau_min, dt)
        if self.directional_slowing:
            xi_dot_f = self.slow_towards_constraints(robot, gains, filt.xi_dot_f, rows, bounds, scale=False)
            filt = setpoint.FilterState(xi_dot_f=xi_dot_f, xi_ref=state.filter.xi_ref + dt * xi_dot_f)
        return filt, k_f

    def _finish(self, robot: Robot, gains: Gains, state: ControllerState, law: LawTerms, dt: float):
        """alpha scaling, the control law u = u_p + alpha u_red, the last guard, and the outputs."""
        # Read by the alpha scaling, the acceleration bound, the law and both guards: in reverse
        # mode their cotangents are computed once (core.fences.cotangent_fence; the Performance guide).
        u_p, u_red = cotangent_fence((law.u_p, law.u_red))
        if self.damped_alpha:
            a_scale = alpha_scale(u_p, u_red, law.bounds[1], law.bounds[0])
        else:
            a_scale = alpha_scale(u_p, u_red, robot.u_max)
        alpha = jnp.minimum(a_scale, gains.alpha_max)
        if self.rated_acceleration:
            alpha = acceleration_alpha(alpha, u_p, u_red, state.u_prev, robot.u_dot_max * dt)
        # The control law of section 3: eq. 3 (redundant_solution) with u0 scaled by alpha, from the
        # two terms already computed, so the limits alpha_scale guarantees hold exactly for u.
        u = u_p + alpha * u_red
        ratio = jnp.max(jnp.abs(u) / robot.u_max)
        u_sent = u / jnp.maximum(ratio, 1.0)
        change = u_sent - state.u_prev
        accel_ratio = jnp.max(jnp.abs(change) / (robot.u_dot_max * dt))
        if self.acceleration_guard:
            # Between two commands within the rated speeds, so the result is too (a box is convex).
            u_sent = state.u_prev + change / jnp.maximum(accel_ratio, 1.0)
        new_state = ControllerState(
            filter=law.filter, arbitration=law.arbitration, alpha=alpha, tangent_sign=law.tangent_sign, u_prev=u_sent
        )
        out = ControlOutput(
            u=u_sent,
            u_p=u_p,
            u_red=u_red,
            alpha=alpha,
            alpha_scale=a_scale,
            u_ratio_raw=ratio,
            accel_ratio_raw=accel_ratio,
            active=law.arbitration.active,
            beta=law.arbitration.beta,
            weights=law.weights,
            potential=law.potential,
            potentials=law.potentials,
            indicators=law.indicators,
            clearance=law.clearance,
            xi=law.xi,
            xi_ref=state.filter.xi_ref,
            xi_dot_f=law.filter.xi_dot_f,
            k_f=law.k_f,
            infeasible=jnp.zeros((), bool),
        )
        return new_state, out


@dataclasses.dataclass(frozen=True)
class ReferenceController(PaperController):
    """The same controller as :class:`PaperController`, in the form the paper writes it.

    :meth:`~PaperController.law_terms` in :data:`~jaxmobman.model.linalg.MATRIX` form: J̄ (2, 4),
    J̄* (4, 2), S (7, 4), I - J̄*J̄ (4, 4) as matrices and ∇P by ``jax.jacobian`` of the
    constraints' potentials, where :class:`PaperController` writes every entry out and uses the
    hand-derived gradients. Slower under ``vmap`` on CPU (tiny matrices innermost); it is kept as
    the readable reference the fast form is tested against, and accepts a full (4, 4) ``Mx``
    through :func:`~jaxmobman.model.kinematics.weighted_pinv`.
    """

    form: ClassVar = linalg.MATRIX
