"""Every constraint's hand-derived gradient against autodiff, the built-in potentials against the
independent reference functions, and a user's constraint inside the paper's arbitration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from user import wall  # a user's constraint, defined outside the package (tests/user/)

import jaxmobman as jm
from jaxmobman import constraints
from jaxmobman.constraints import JointLimitConstraint, ManipulabilityConstraint, ObstacleConstraint, make_context
from jaxmobman.constraints.reference import PotentialParams, arm_manipulability, potentials
from jaxmobman.controllers.paper import ReferenceController

EVERY_CONSTRAINT = [
    ObstacleConstraint(),
    JointLimitConstraint(0),
    JointLimitConstraint(1),
    JointLimitConstraint(0, barrier=False),
    JointLimitConstraint(1, barrier=False),
    ManipulabilityConstraint(),
    ManipulabilityConstraint(arm=False),
    wall.WallConstraint(),
]


def _configurations(rng, n=30):
    """Random configurations (some beyond the joint limits: the bowl's floor branch), obstacles
    within influence, some masked: (n, 7), (n, 5, 2), (n, 5)."""
    q = rng.uniform(-2.6, 2.6, (n, 7))
    q[:, 2:4] = rng.uniform(-1, 1, (n, 2))
    return jnp.asarray(q), jnp.asarray(rng.uniform(-1.2, 1.2, (n, 5, 2))), jnp.asarray(rng.uniform(size=(n, 5)) < 0.8)


@pytest.mark.parametrize("constraint", EVERY_CONSTRAINT, ids=lambda c: f"{c.name}-{c!r}"[:60])
def test_every_constraint_hand_gradient_matches_autodiff(x64, rng, constraint):
    robot = jm.Robot(arm_mount=(0.2, -0.05))
    gains = jm.Gains(joint_influence=0.55)

    def potential(q, obstacles, mask):
        return constraint.potential(make_context(robot, gains, q, obstacles, mask))

    def hand(q, obstacles, mask):
        grad = constraint.gradient(make_context(robot, gains, q, obstacles, mask))
        known_zero = jnp.asarray([isinstance(g, float) and g == 0.0 for g in grad])
        return jnp.stack(jnp.broadcast_arrays(*grad, q[0])[:7]), known_zero

    batch = _configurations(rng)
    auto = jax.jit(jax.vmap(jax.grad(potential)))(*batch)
    derived, known_zero = jax.jit(jax.vmap(hand))(*batch)
    np.testing.assert_allclose(derived, auto, rtol=1e-9, atol=1e-10)
    # A partial the gradient declares zero (the Python 0.0 the fast form skips) is zero to rounding.
    assert float(jnp.max(jnp.abs(jnp.where(known_zero, auto, 0.0)))) < 1e-12


@pytest.mark.parametrize("barrier", [True, False], ids=["barrier", "bowl"])
def test_builtin_potentials_and_context_match_the_reference_functions(x64, rng, barrier):
    """The constraints' scalar potentials against :func:`jaxmobman.constraints.reference.potentials`, written
    independently with matrices (J̄ J̄ᵀ, norms)."""
    robot, gains = jm.Robot(arm_mount=(0.2, -0.05)), jm.Gains(joint_influence=0.55)
    items = (ObstacleConstraint(), JointLimitConstraint(0, barrier=barrier), JointLimitConstraint(1, barrier=barrier))
    items = (*items, ManipulabilityConstraint())
    params = PotentialParams(gains.obstacle_influence, gains.joint_influence, barrier)
    for q, obstacles, mask in zip(*_configurations(rng, 10)):
        ctx = make_context(robot, gains, q, obstacles, mask)
        np.testing.assert_allclose(
            constraints.potentials(items, ctx), potentials(robot, q, obstacles, mask, params), rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(ctx.manipulability, jm.manipulability(robot, q), rtol=1e-12)
        np.testing.assert_allclose(ctx.arm_manipulability, arm_manipulability(robot, q), rtol=1e-10, atol=1e-14)


def _drive_east(steps=500):
    t = jnp.arange(steps)
    joystick = jnp.stack([jnp.full(steps, 0.25), jnp.zeros(steps)], axis=-1) * (t[:, None] > 20)
    q0 = jnp.asarray([0.5, -1.0, -0.6, 0.0, 0.0, 0.0, 0.0])
    return jm.Scenario(joystick, jnp.full((1, 2), 50.0), jnp.zeros((1,), bool), q0)


def test_a_user_constraint_joins_the_paper_arbitration():
    """The wall of tests/user/wall.py arbitrated by the paper's controller with its own four: it
    becomes the active constraint as the platform nears the wall, and the platform stays west."""
    robot, gains = jm.Robot(), jm.Gains()
    names = jm.controllers.constraint_names(wall.paper)
    assert names == ("obstacle", "joint_limit_qb1", "joint_limit_qb2", "wall", "manipulability")
    free = jm.rollout(jm.KinematicPlant(), jm.PaperController(), robot, gains, _drive_east())
    walled = jm.rollout(jm.KinematicPlant(), wall.paper, robot, gains, _drive_east())
    edge = wall.WallConstraint().wall_x - float(robot.platform_radius)
    assert float(jnp.max(free.q[:, 2])) > edge  # without it the platform crosses the wall
    assert float(jnp.max(walled.q[:, 2])) < edge
    assert walled.indicators.shape[-1] == 5 and bool(jnp.any(walled.active == names.index("wall")))
    # The fast and the matrix forms agree on the user's constraint too (its hand gradient in one,
    # autodiff of its potential in the other).
    ref = jm.rollout(
        jm.KinematicPlant(),
        ReferenceController(extra_constraints=(wall.WallConstraint(),)),
        robot,
        gains,
        _drive_east(),
    )
    np.testing.assert_allclose(ref.q, walled.q, atol=2e-4)


def test_constraint_sets_and_priorities_are_checked_by_name():
    class NoPotential:
        name = "half"

        def indicator(self, ctx):
            return ctx.q[0]

        def thresholds(self, gains):
            return gains.obstacle_on, gains.obstacle_off

        def damper(self, ctx):
            return None

    with pytest.raises(ValueError, match="has no method 'potential'"):
        jm.PaperController(extra_constraints=(NoPotential(),))
    with pytest.raises(ValueError, match="names must be unique"):
        jm.PaperController(extra_constraints=(ObstacleConstraint(),))
    with pytest.raises(ValueError, match=r"permutation of \(0, 1, 2, 3, 4\)"):
        jm.PaperController(extra_constraints=(wall.WallConstraint(),), priority=(0, 1, 2, 3))
    assert jm.PaperController(extra_constraints=(wall.WallConstraint(),), priority=[4, 0, 1, 2, 3]).priority == (
        4,
        0,
        1,
        2,
        3,
    )
    jm.WholeBodyQP(constraints=(NoPotential(), ManipulabilityConstraint()))  # a QP needs no potential...
    with pytest.raises(ValueError, match="no method 'gradient'"):
        jm.WholeBodyQP(constraints=(ManipulabilityConstraint(), NoPotential()))  # ...but its default one does
