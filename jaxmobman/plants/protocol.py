"""The protocol every plant follows, so the rollout, the sweeps and the metrics take any of them."""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax

from jaxmobman.model.robot import Robot


class PlantOutput(NamedTuple):
    """What a plant step reports besides its new state."""

    u_applied: jax.Array  # (4,) [qb1_dot, qb2_dot, v, omega] realised at the end of the step
    saturated: jax.Array  # () bool, an actuator hit its torque (peak acceleration) limit


@runtime_checkable
class Plant(Protocol):
    """A plant as a pure ``init``/``step`` pair (hashable: a static argument of the jitted rollout).

    Every plant's state exposes the configuration as ``q`` (7,). A physical plant builds its model
    from the :class:`~jaxmobman.model.robot.Robot` it was made with and steps that robot whatever
    ``robot`` it is handed (see :func:`jaxmobman.plants.check_robot`); the kinematic plant reads the
    traced ``robot`` (so gradients flow into its geometry).
    """

    def init(self, robot: Robot, q0: jax.Array) -> Any:
        """The state at rest in configuration ``q0`` (7,)."""

    def step(self, robot: Robot, state: Any, u: jax.Array, dt: float) -> tuple[Any, PlantOutput]:
        """Hold the command ``u`` (4,) for one control period ``dt`` [s]."""
