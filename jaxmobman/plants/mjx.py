"""The dynamics tier on MJX: the physical model stepped inside the rollout's scan."""

from __future__ import annotations

import dataclasses
from functools import cached_property
from typing import ClassVar

import jax
import jax.numpy as jnp

from jaxmobman.model.robot import Robot
from jaxmobman.plants.kinematic import u_to_actuators
from jaxmobman.plants.physical import PhysicalPlantBase, PhysicsState, import_mjx
from jaxmobman.plants.protocol import Capabilities, PlantOutput


@dataclasses.dataclass(frozen=True)
class MJXPlant(PhysicalPlantBase):
    """Dynamics tier on MJX: the physics substeps of a control period run in a ``lax.scan``.

    Jittable, vmappable and differentiable (gradients flow through the physics into the gains; the
    tuning guide says which gradients are useful). On CPU keep at most 512 scenarios per device and
    call (MJX stalled at 768 and more in one call on this machine); the sweep caps its chunks so.
    """

    name: str = "mjx"
    #: Forward-mode gradients only (its constraint solver is a ``while_loop`` with a tolerance); MJX
    #: on CPU stalled at 768 and more scenarios in one call, and forward-mode gradients at 64 x 7 =
    #: 448 scenario-tangent pairs (16 x 7 ran).
    capabilities: ClassVar[Capabilities] = Capabilities(
        gradient_mode="forward", max_batch_per_device=512, max_tangent_batch=128
    )

    def __post_init__(self):
        super().__post_init__()
        _ = self.mjx_model  # put the model now, outside any trace

    @cached_property
    def mjx_model(self):
        """The MJX model (``mjx.Model``)."""
        mjx = import_mjx()

        with jax.numpy_rank_promotion("allow"):
            return mjx.put_model(self.mj_model)

    def step(self, robot: Robot, state: PhysicsState, u: jax.Array, dt: float) -> tuple[PhysicsState, PlantOutput]:
        """Hold the servo references of ``u`` (4,) for one control period ``dt`` [s]. The plant's own
        robot maps u to the actuators, as it built the physics (``robot`` is not read)."""
        del robot
        mjx = import_mjx()

        n = self.substeps(dt)
        model = self.mjx_model
        limits = jnp.asarray(self.torque_limits, state.qpos.dtype)
        with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit rank promotion
            data = mjx.make_data(model)
            cast = lambda x, like: x.astype(like.dtype)  # noqa: E731
            data = data.replace(
                qpos=cast(state.qpos, data.qpos),
                qvel=cast(state.qvel, data.qvel),
                qacc_warmstart=cast(state.warmstart, data.qacc_warmstart),
                ctrl=cast(u_to_actuators(self.robot, u), data.ctrl),
            )

            def substep(carry, _):
                data, ratio = carry
                data = mjx.step(model, data)
                ratio = jnp.maximum(ratio, jnp.max(jnp.abs(data.actuator_force) / limits))
                return (data, ratio), None

            (data, ratio), _ = jax.lax.scan(substep, (data, jnp.zeros((), limits.dtype)), None, length=n)
        dtype = state.qpos.dtype
        return self._finish(
            state, data.qpos.astype(dtype), data.qvel.astype(dtype), data.qacc_warmstart.astype(dtype), ratio
        )
