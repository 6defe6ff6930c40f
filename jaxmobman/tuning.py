"""Gain tuning under its earlier name: the names below now live in :mod:`jaxmobman.tune`
(:mod:`~jaxmobman.tune.loss`, :mod:`~jaxmobman.tune.params`, :mod:`~jaxmobman.tune.problem`,
:mod:`~jaxmobman.tune.methods`, :mod:`~jaxmobman.tune.runner`) and the methods' comparison in
:mod:`jaxmobman.studies.tuning_methods`. Kept for one release; import from the new homes."""

from jaxmobman.studies.tuning_methods import compare_methods, format_comparison
from jaxmobman.tune.config import TUNING_METHODS as METHODS
from jaxmobman.tune.loss import LossConfig, scenario_loss
from jaxmobman.tune.params import DEFAULT_PARAMETERS, OPTIONAL_PARAMETERS, gains_to_theta, theta_to_gains
from jaxmobman.tune.problem import Problem, all_parameters, batch_loss, evaluate, loss_and_grad
from jaxmobman.tune.runner import TuneConfig, held_out, scenario_sets, tune

__all__ = [
    "DEFAULT_PARAMETERS",
    "METHODS",
    "OPTIONAL_PARAMETERS",
    "LossConfig",
    "Problem",
    "TuneConfig",
    "all_parameters",
    "batch_loss",
    "compare_methods",
    "evaluate",
    "format_comparison",
    "gains_to_theta",
    "held_out",
    "loss_and_grad",
    "scenario_loss",
    "scenario_sets",
    "theta_to_gains",
    "tune",
]
