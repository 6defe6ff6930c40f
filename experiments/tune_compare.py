"""Gradient tuning against CMA-ES and random search: seeds, budgets and parameter sets, with intervals.

    python experiments/tune_compare.py --out runs/tune_compare
    python experiments/tune_compare.py --seeds 0 --iterations 120 --sets W,K,alpha_max   # one run

A thin wrapper of :func:`jaxmobman.studies.tuning_seeds.run_study`: for every seed, every gradient budget
(``--iterations``) and every parameter set (``--sets``: ``W,K,alpha_max`` and ``all``, every
continuous gain the controller reads), runs the methods (the gradient, with ``--clip-scenarios``
its clipped form and with ``--switch-correction`` its switch-corrected form; the smoothed gradient,
CMA-ES and random search) on the seed's training and validation sets, the gradient-free ones with
``--budget-ratio`` times the gradient's rollouts; evaluates each method's gains on the seed's
held-out set along the way (learning curves) and at the end; writes ``study.json`` (held-out loss
with 95 % t intervals over seeds, pooled success with Wilson intervals, the rollouts the gradient
needed to reach CMA-ES's final held-out loss), ``study_curves.png`` and one folder per run. An
interrupted study resumes where it stopped.
"""

import sys

from jaxmobman.studies.tuning_seeds import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/tune_compare.py"))
