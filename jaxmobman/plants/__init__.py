"""The plants: the robot the controller drives, one protocol (:class:`Plant`), made by tier name.

- ``"kinematic"``: :class:`KinematicPlant` (``kinematic.py``), velocity loops on first-order motors
  and an exact unicycle;
- ``"mjx"``: :class:`~jaxmobman.plants.mjx.MJXPlant`, the physical model (``mjcf.py``,
  ``physical.py``) stepped by MJX inside the rollout;
- ``"mujoco"``: :class:`~jaxmobman.plants.mujoco.MujocoPlant`, the same model stepped by C MuJoCo.

The physical plants are imported on first use (they load MuJoCo and MJX).
"""

from __future__ import annotations

import importlib
from typing import Any

import jax

from jaxmobman.model.robot import Robot
from jaxmobman.plants.kinematic import KinematicPlant, PlantState, actuator_ratings, actuators_to_u, u_to_actuators
from jaxmobman.plants.protocol import Capabilities, Plant, PlantOutput

#: The tier names, in the order the CLI lists them.
TIERS = ("kinematic", "mjx", "mujoco")

_LAZY = {"MJXPlant": "jaxmobman.plants.mjx", "MujocoPlant": "jaxmobman.plants.mujoco"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxmobman.plants' has no attribute {name!r}")


#: The class of each tier's plant, by name (the physical ones imported on first use).
_TIER_CLASSES = {"kinematic": "KinematicPlant", "mjx": "MJXPlant", "mujoco": "MujocoPlant"}


def _plant_class(tier: str) -> type:
    if tier not in _TIER_CLASSES:
        raise ValueError(f"tier = {tier!r}: expected one of {TIERS}")
    name = _TIER_CLASSES[tier]
    return KinematicPlant if name == "KinematicPlant" else __getattr__(name)


def make_plant(tier: str, robot: Robot | None = None, **settings: Any):
    """The plant of a tier name (:data:`TIERS`); the physical ones model ``robot`` (default
    ``Robot()``), with ``settings`` their fields (``timestep``, ``wheel``, ...)."""
    cls = _plant_class(tier)
    return cls(**settings) if cls is KinematicPlant else cls(robot=robot, **settings)


def capabilities(tier: str) -> Capabilities:
    """What the plant of a tier name (:data:`TIERS`) can do (:class:`Capabilities`), without building it."""
    return _plant_class(tier).capabilities


def check_robot(plant, robot: Robot) -> None:
    """Raise ValueError when a physical ``plant`` was built for another robot than ``robot``: its
    physics would simulate one robot while the controller drives another."""
    own = getattr(plant, "robot", None)
    if own is None or robot is None:
        return
    leaves = jax.tree_util.tree_leaves(robot)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return  # traced (inside jit or grad): checked where the robot was concrete
    if own.to_dict() != robot.to_dict():
        raise ValueError(
            f"{type(plant).__name__} models another robot than the one given; build the plant from it "
            "(jaxmobman.plants.make_plant(tier, robot))"
        )


__all__ = [
    "TIERS",
    "Capabilities",
    "KinematicPlant",
    "MJXPlant",
    "MujocoPlant",
    "Plant",
    "PlantOutput",
    "PlantState",
    "actuator_ratings",
    "actuators_to_u",
    "capabilities",
    "check_robot",
    "make_plant",
    "u_to_actuators",
]
