"""A tuning run's settings (:class:`TuneConfig`), light to import: the command line reads its
defaults (``jaxmobman tune --help``) without loading the optimisers."""

from __future__ import annotations

import dataclasses
import math

from jaxmobman.tune.params import DEFAULT_PARAMETERS, check_parameters

#: The tuning methods, each run by a loop of :mod:`jaxmobman.tune.methods`.
TUNING_METHODS = ("grad", "smoothed", "cmaes", "random")
#: Held-out scenarios a run is evaluated on after tuning (:func:`jaxmobman.tune.runner.held_out`).
N_TEST = 2048


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A tuning run (every field is recorded in ``history.json``).

    Attributes:
      method: "grad", "cmaes" or "random".
      iterations: optimiser steps (grad), generations (cmaes) or candidate batches (random).
      batch_size: training scenarios per loss evaluation (one minibatch).
      n_train, n_val: sizes of the training and validation sets (drawn from ``seed``).
      horizon: control steps per scenario.
      seed: seed of the scenario sets and of the optimiser's randomness.
      parameters: the tuned fields (module docstring).
      learning_rate: peak Adam step on the log-parameters (grad).
      clip_norm: global gradient-norm clip (grad).
      popsize: candidates per generation or per random batch (cmaes, random).
      sigma0: initial CMA-ES step / random-search spread, on the log-parameters.
      validate_every: iterations between exact validations (and file writes).
      patience: validations without improvement before early stopping (0: never stop early).
      backtrack: (grad) at a validation that does not improve on the best, go back to the best
        gains so far, restart Adam (and its warm-up) there and halve its steps (off by default;
        measured in the documentation's tuning studies).
      splits: each minibatch gradient (and each population) is computed in this many equal
        slices spread over the local devices; a fixed count keeps results independent of the
        number of devices.
      clip_scenarios: (grad) 0: the gradient of the minibatch's mean loss; q in (0, 1]: the mean
        of its scenarios' gradients, each clipped at the q-quantile of their norms
        (:func:`clipped_mean`; measured in the documentation's tuning studies).
      switch_correction: (grad) 0: off; q in (0, 1]: add to the exact-switch gradient a
        randomised-smoothing estimate of what it misses at the arbitration's switches
        (:func:`switch_correction`): each scenario of the minibatch is also rolled out at
        ``theta +- SMOOTHING eps_i`` along a direction of its own, its own gradient the control
        variate, and what the gradient missed clipped at the q-quantile of the minibatch's (1: not
        clipped). Two more forward rollouts per scenario, counted in the run's rollouts (measured
        in the documentation's tuning studies: no better than the plain gradient).
    """

    method: str = "grad"
    iterations: int = 200
    batch_size: int = 32
    n_train: int = 512
    n_val: int = 256
    horizon: int = 2000
    seed: int = 0
    parameters: tuple[str, ...] = DEFAULT_PARAMETERS
    learning_rate: float = 0.05
    clip_norm: float = 1.0
    popsize: int = 8
    sigma0: float = 0.3
    validate_every: int = 10
    patience: int = 0
    splits: int = 2
    backtrack: bool = False
    clip_scenarios: float = 0.0
    switch_correction: float = 0.0

    def __post_init__(self):
        if self.method not in TUNING_METHODS:
            raise ValueError(f"TuneConfig.method = {self.method!r}: expected one of {TUNING_METHODS}")
        for name in ("iterations", "batch_size", "n_train", "n_val", "horizon", "popsize", "validate_every", "splits"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected an integer >= 1")
        if self.batch_size > self.n_train:
            raise ValueError(f"TuneConfig.batch_size = {self.batch_size}: expected <= n_train = {self.n_train}")
        if self.batch_size % self.splits:
            raise ValueError(
                f"TuneConfig.batch_size = {self.batch_size}: expected a multiple of splits = {self.splits}"
            )
        if not (isinstance(self.patience, int) and self.patience >= 0):
            raise ValueError(f"TuneConfig.patience = {self.patience!r}: expected an integer >= 0")
        if not isinstance(self.backtrack, bool):
            raise ValueError(f"TuneConfig.backtrack = {self.backtrack!r}: expected True or False")
        for name in ("clip_scenarios", "switch_correction"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int | float) and 0 <= value <= 1):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected 0 (off) or a quantile in (0, 1]")
            if value and self.method != "grad":
                raise ValueError(
                    f"TuneConfig.{name} = {value!r} with method {self.method!r}: it acts on the gradient of "
                    "method 'grad'"
                )
        for name in ("learning_rate", "clip_norm", "sigma0"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"TuneConfig.{name} = {value!r}: expected a finite number > 0")
        object.__setattr__(self, "parameters", check_parameters(tuple(self.parameters)))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["parameters"] = list(self.parameters)
        return d
