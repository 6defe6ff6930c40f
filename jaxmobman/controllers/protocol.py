"""The protocol every controller of the testbed follows, so that every runner takes any of them."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax

from jaxmobman.controllers.state import ControlOutput
from jaxmobman.model.gains import Gains
from jaxmobman.model.robot import Robot


@runtime_checkable
class Controller(Protocol):
    """A reactive controller as a pure ``init``/``measure``/``step`` triple (hashable: it is a
    static argument of the jitted rollout, so a frozen dataclass is the natural form).

    ``constraints`` names what its trajectories' ``indicators`` and ``potentials`` columns hold
    (a tuple of :class:`~jaxmobman.constraints.Constraint`, or of their names).
    """

    constraints: tuple

    def init(self, robot: Robot, gains: Gains, q0: jax.Array, n_obstacles: int) -> Any:
        """The controller's state at rest in configuration ``q0`` (7,), any pytree."""

    def measure(self, robot: Robot, q: jax.Array) -> Any:
        """Terms of the measured ``q`` (7,) the step needs, computed once at the end of the
        previous step and handed to :meth:`step` (a pytree; None if nothing)."""

    def step(
        self,
        robot: Robot,
        gains: Gains,
        state: Any,
        q: jax.Array,
        xi_dot_cmd: jax.Array,
        obstacles: jax.Array,
        mask: jax.Array,
        dt: float,
        arm: Any = None,
    ) -> tuple[Any, ControlOutput]:
        """One control period: the next state and the :class:`~jaxmobman.ControlOutput`
        (``arm`` is :meth:`measure` of ``q``)."""


def constraint_names(controller) -> tuple[str, ...]:
    """The names of the columns of a controller's indicators (its ``constraints``)."""
    from jaxmobman.constraints import names

    items = getattr(controller, "constraints", None)
    if items is None:
        raise ValueError(f"controller {controller!r}: expected a 'constraints' attribute (a tuple of constraints)")
    if all(isinstance(c, str) for c in items):
        return tuple(items)
    return names(items)


def check_controller(controller) -> None:
    """Raise ValueError naming what a controller lacks of the :class:`Controller` protocol."""
    missing = [m for m in ("init", "measure", "step") if not callable(getattr(controller, m, None))]
    if missing:
        raise ValueError(
            f"controller {controller!r}: missing method(s) {missing}; expected init, measure and step "
            "(jaxmobman.controllers.Controller)"
        )
    constraint_names(controller)
    try:
        hash(controller)
    except TypeError:
        raise ValueError(
            f"controller {controller!r}: must be hashable (a static argument of the jitted rollout); "
            "use a frozen dataclass"
        ) from None
