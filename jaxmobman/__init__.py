"""jaxmobman: a differentiable batch simulator of a wheeled mobile manipulator under the reactive,
redundancy-based controller of Padois, Fourquet & Chiron (IFAC SYROCO 2006).

Data flow: robot + scenario -> controller -> plant -> rollout -> metrics -> loss -> optimizer.
"""

from jaxmobman import constraints, controllers
from jaxmobman._version import __version__
from jaxmobman.constraints.names import CONSTRAINTS
from jaxmobman.controllers import CONTROLLERS, Controller, PaperQP, WholeBodyQP, load_controller, make_controller
from jaxmobman.controllers.paper import FIXES, PaperController
from jaxmobman.controllers.state import ControllerState, ControlOutput
from jaxmobman.model.arbitration import ArbitrationState
from jaxmobman.model.gains import Gains
from jaxmobman.model.kinematics import (
    end_effector,
    input_matrix,
    jacobian,
    jacobian_bar,
    manipulability,
    redundant_solution,
    weighted_pinv,
)
from jaxmobman.model.law import alpha_scale
from jaxmobman.model.robot import Robot
from jaxmobman.plants import KinematicPlant, Plant, PlantOutput, PlantState
from jaxmobman.sim.batching import map_chunks
from jaxmobman.sim.rollout import Trajectory, batch_rollout, rollout
from jaxmobman.sim.scenario import (
    GeneratorConfig,
    Scenario,
    ScenarioError,
    load_scenarios,
    paper_scenario,
    random_scenarios,
    save_scenarios,
    validate_scenarios,
)

#: The dynamics tier's plants, imported on first use (they load MuJoCo and MJX).
_LAZY = {"MJXPlant": "jaxmobman.plants", "MujocoPlant": "jaxmobman.plants"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxmobman' has no attribute {name!r}")


__all__ = [
    "CONSTRAINTS",
    "CONTROLLERS",
    "FIXES",
    "ArbitrationState",
    "ControlOutput",
    "Controller",
    "ControllerState",
    "Gains",
    "GeneratorConfig",
    "KinematicPlant",
    "MJXPlant",
    "MujocoPlant",
    "PaperController",
    "PaperQP",
    "Plant",
    "PlantOutput",
    "PlantState",
    "Robot",
    "Scenario",
    "ScenarioError",
    "Trajectory",
    "WholeBodyQP",
    "__version__",
    "alpha_scale",
    "batch_rollout",
    "constraints",
    "controllers",
    "end_effector",
    "input_matrix",
    "jacobian",
    "jacobian_bar",
    "load_controller",
    "load_scenarios",
    "make_controller",
    "manipulability",
    "map_chunks",
    "paper_scenario",
    "random_scenarios",
    "redundant_solution",
    "rollout",
    "save_scenarios",
    "validate_scenarios",
    "weighted_pinv",
]
