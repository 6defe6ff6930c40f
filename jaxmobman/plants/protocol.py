"""The protocol every plant follows, so the rollout, the sweeps and the metrics take any of them."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import jax

from jaxmobman.model.robot import Robot


class PlantOutput(NamedTuple):
    """What a plant step reports besides its new state."""

    u_applied: jax.Array  # (4,) [qb1_dot, qb2_dot, v, omega] realised at the end of the step
    saturated: jax.Array  # () bool, an actuator hit its torque (peak acceleration) limit


@dataclasses.dataclass(frozen=True)
class Capabilities:
    """What a plant can do, which the runners (sweeps, tuning, sim-to-sim) read instead of its tier's name.

    Attributes:
      gradient_mode: how gradients go through its steps: ``"reverse"`` (``jax.grad``),
        ``"forward"`` (``jax.jvp`` only: MJX's constraint solver is a ``while_loop``), or None (not
        differentiable: C MuJoCo's physics run outside JAX).
      host_callback: its steps call back into Python (C MuJoCo): its programs cannot be exported
        (``jax.export``) into the program cache, and it runs on one JAX device (its physics threads
        use every core; callbacks from several devices would take turns on the GIL).
      max_batch_per_device: most scenarios one call takes per device (None: no limit).
      max_tangent_batch: most scenario-tangent pairs one forward-mode gradient takes per call.
      wide_cpu_chunks: a sweep on CPU takes :data:`jaxmobman.sim.batching.CPU_SWEEP_CHUNK` scenarios a
        chunk (it was fastest there), else the narrower :data:`jaxmobman.sim.batching.DEFAULT_CHUNK`.
    """

    gradient_mode: str | None = "reverse"
    host_callback: bool = False
    max_batch_per_device: int | None = None
    max_tangent_batch: int | None = None
    wide_cpu_chunks: bool = False

    def __post_init__(self):
        if self.gradient_mode not in ("reverse", "forward", None):
            raise ValueError(f"gradient_mode = {self.gradient_mode!r}: expected 'reverse', 'forward' or None")


@runtime_checkable
class Plant(Protocol):
    """A plant as a pure ``init``/``step`` pair (hashable: a static argument of the jitted rollout).

    Every plant's state exposes the configuration as ``q`` (7,). A physical plant builds its model
    from the :class:`~jaxmobman.model.robot.Robot` it was made with and steps that robot whatever
    ``robot`` it is handed (see :func:`jaxmobman.plants.check_robot`); the kinematic plant reads the
    traced ``robot`` (so gradients flow into its geometry). ``capabilities`` says what the runners
    may do with it.
    """

    capabilities: ClassVar[Capabilities]

    def init(self, robot: Robot, q0: jax.Array) -> Any:
        """The state at rest in configuration ``q0`` (7,)."""

    def step(self, robot: Robot, state: Any, u: jax.Array, dt: float) -> tuple[Any, PlantOutput]:
        """Hold the command ``u`` (4,) for one control period ``dt`` [s]."""
