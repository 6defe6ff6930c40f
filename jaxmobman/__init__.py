"""jaxmobman: a differentiable batch simulator of a wheeled mobile manipulator under the reactive,
redundancy-based controller of Padois, Fourquet & Chiron (IFAC SYROCO 2006).

Data flow: robot + scenario -> controller -> plant -> rollout -> metrics -> loss -> optimizer.
"""

from jaxmobman import constraints, controllers
from jaxmobman.arbitration import ArbitrationState
from jaxmobman.closed_loop import Trajectory, batch_rollout, map_chunks, rollout
from jaxmobman.control import ControllerState, ControlOutput, Gains, alpha_scale
from jaxmobman.controllers import CONTROLLERS, Controller, PaperQP, WholeBodyQP, load_controller, make_controller
from jaxmobman.controllers.paper import FIXES, PaperController
from jaxmobman.kinematics import (
    end_effector,
    input_matrix,
    jacobian,
    jacobian_bar,
    manipulability,
    redundant_solution,
    weighted_pinv,
)
from jaxmobman.plants import KinematicPlant, Plant, PlantOutput, PlantState
from jaxmobman.potentials import CONSTRAINTS
from jaxmobman.robot import Robot
from jaxmobman.scenario import (
    GeneratorConfig,
    Scenario,
    ScenarioError,
    load_scenarios,
    paper_scenario,
    random_scenarios,
    save_scenarios,
    validate_scenarios,
)

__version__ = "0.1.0"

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
