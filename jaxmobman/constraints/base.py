r"""What every secondary constraint provides, and what it reads at one configuration.

A constraint is an object with a ``name`` and, at a :class:`Context`:

- an ``indicator`` (a scalar, low on the dangerous side) and activation and deactivation
  ``thresholds``, for the paper's arbitration (and the distance at which a whole-body QP's
  damper engages);
- a ``potential`` P(q) to be minimised through the redundancy (paper section 3) and its
  hand-derived ``gradient`` :math:`\partial P/\partial q` (7 partials; ``tests/test_constraints.py``
  checks every constraint's against ``jax.grad`` of its potential);
- a ``damper``: the bounds it puts on the control inputs :math:`u = [\dot q_{b1}, \dot q_{b2}, v,
  \omega]` this period. For this robot every damper bounds one input (the platform's obstacle
  clearance rate is :math:`-(n \cdot h)\,v`, O_p being the disc's centre; a joint's margin rate is
  its own rate), so a set of constraints gives a box on u: the form
  :func:`jaxmobman.core.boxqp.solve_box_qp` solves.

:func:`make_context` computes the context once per control step, from q alone, so it can be
differentiated (the reference form of the control law takes ``jax.jacobian`` of the potentials
through it).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from jaxmobman.constraints.names import FAR
from jaxmobman.core.fences import cotangent_fence
from jaxmobman.core.numerics import safe_div, safe_sqrt
from jaxmobman.model.kinematics import ArmTerms, arm_terms, manipulability_minors
from jaxmobman.model.robot import Robot


class Context(NamedTuple):
    """What a constraint reads at one configuration (computed once per control step)."""

    robot: Robot
    gains: Any  # jaxmobman.Gains
    q: jax.Array  # (7,) measured configuration
    clearance: jax.Array  # (K,) [m] platform clearance to each obstacle (FAR where masked)
    n_dot_h: jax.Array  # (K,) each obstacle's unit normal (obstacle -> O_p) dotted with the heading
    manipulability: jax.Array  # () w = sqrt(det(J̄ J̄ᵀ))
    arm_manipulability: jax.Array  # () |w_b| = l1 l2 |sin qb2|
    obstacles: jax.Array  # (K, 2) [m] point obstacles
    mask: jax.Array  # (K,) bool, which of them exist
    arm: ArmTerms  # the trigonometric terms of q
    normal_x: jax.Array  # (K,) unit vector from each obstacle to O_p, x (0 where they coincide)
    normal_y: jax.Array  # (K,) ... y


def make_context(
    robot: Robot, gains, q: jax.Array, obstacles: jax.Array, mask: jax.Array, arm: ArmTerms | None = None
) -> Context:
    """The :class:`Context` at configuration ``q`` (7,) (``arm``: :func:`~jaxmobman.model.kinematics.arm_terms`
    of q when the caller has it), written on scalars and differentiable in q."""
    arm = arm_terms(robot, q) if arm is None else arm
    dx = q[2] - obstacles[:, 0]
    dy = q[3] - obstacles[:, 1]
    dist = safe_sqrt(dx * dx + dy * dy)
    nx, ny = safe_div(dx, dist), safe_div(dy, dist)
    clearance = jnp.where(mask, dist - robot.platform_radius, FAR)
    minors = manipulability_minors(arm).minors
    det = sum(m * m for m in minors)
    # Read by every constraint's indicator, potential, gradient and damper: in reverse mode their
    # cotangents are computed once (jaxmobman.core.fences.cotangent_fence; the *Performance* guide).
    clearance, n_dot_h, manipulability, arm_manipulability, nx, ny = cotangent_fence(
        (clearance, nx * arm.c + ny * arm.s, safe_sqrt(det), jnp.abs(minors[0]), nx, ny)
    )
    return Context(
        robot=robot,
        gains=gains,
        q=q,
        clearance=clearance,
        n_dot_h=n_dot_h,
        manipulability=manipulability,
        arm_manipulability=arm_manipulability,
        obstacles=obstacles,
        mask=mask,
        arm=arm,
        normal_x=nx,
        normal_y=ny,
    )


class Bounds(NamedTuple):
    """A box on the inputs: ``lower <= u <= upper``, each (4,)."""

    lower: jax.Array
    upper: jax.Array


@runtime_checkable
class Constraint(Protocol):
    """A secondary constraint (see the module docstring)."""

    name: str

    def indicator(self, ctx: Context) -> jax.Array:
        """() low on the dangerous side (a clearance [m], a margin [rad], a manipulability)."""

    def thresholds(self, gains) -> tuple[jax.Array, jax.Array]:
        """``(on, off)``: the indicator activates the constraint below ``on`` and releases it
        above ``off`` (``on < off``)."""

    def damper(self, ctx: Context) -> Bounds | None:
        """The bounds this constraint puts on u this period, or None for none."""

    def potential(self, ctx: Context) -> jax.Array:
        """() the potential P(q) the redundancy term descends while the constraint is active."""

    def gradient(self, ctx: Context) -> tuple | jax.Array:
        """The 7 partials dP/dq of :meth:`potential`, derived by hand: a tuple (the Python number
        0.0 for a partial known to be zero, which the fast form then skips) or a (7,) array."""


#: The methods the paper's controller reads; a whole-body QP needs the first three only.
METHODS = ("indicator", "thresholds", "damper", "potential", "gradient")


def unbounded(robot: Robot) -> Bounds:
    """The rated speeds: ``-u_max <= u <= u_max``."""
    return Bounds(-robot.u_max, robot.u_max)


def intersect(robot: Robot, dampers: list[Bounds | None]) -> Bounds:
    """The box of the rated speeds narrowed by every damper (lower <= 0 <= upper is kept)."""
    box = unbounded(robot)
    lower, upper = box.lower, box.upper
    for b in dampers:
        if b is not None:
            lower, upper = jnp.maximum(lower, b.lower), jnp.minimum(upper, b.upper)
    return Bounds(lower, upper)


def input_bounds(constraints, ctx: Context) -> Bounds:
    """The rated speeds narrowed by the dampers of ``constraints`` at ``ctx``."""
    return intersect(ctx.robot, [c.damper(ctx) for c in constraints])


def potentials(constraints, ctx: Context) -> jax.Array:
    """(C,) every constraint's potential, in the order of ``constraints``."""
    return jnp.stack([c.potential(ctx) for c in constraints])


def check(owner: str, constraints, methods: tuple[str, ...] = METHODS) -> tuple[str, ...]:
    """The constraints' names, after checking each has ``methods``; ValueError naming what lacks."""
    out = names(constraints)
    if not constraints:
        raise ValueError(f"{owner}.constraints: expected at least one constraint (the default one last)")
    for c in constraints:
        for method in methods:
            if not callable(getattr(c, method, None)):
                raise ValueError(
                    f"{owner}.constraints: {c!r} has no method {method!r} (jaxmobman.constraints.Constraint)"
                )
    return out


def indicators(constraints, ctx: Context) -> jax.Array:
    """(C,) every constraint's indicator, in the order of ``constraints``."""
    return jnp.stack([c.indicator(ctx) for c in constraints])


def thresholds(constraints, gains) -> tuple[jax.Array, jax.Array]:
    """(C,) activation and (C,) deactivation thresholds, in the order of ``constraints``."""
    pairs = [c.thresholds(gains) for c in constraints]
    return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])


def names(constraints) -> tuple[str, ...]:
    """The constraints' names; raises ValueError if two share one or a name is not a string."""
    out = tuple(getattr(c, "name", None) for c in constraints)
    for c, name in zip(constraints, out):
        if not isinstance(name, str) or not name:
            raise ValueError(f"constraint {c!r}: expected a non-empty string attribute 'name', got {name!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"constraints: names must be unique, got {list(out)}")
    return out
