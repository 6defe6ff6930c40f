"""Every controller of the testbed tuned by gradients, and its gains carried over to C MuJoCo.

    python experiments/tune_controllers.py --out runs/tune_controllers

A thin wrapper of :func:`jaxmobman.studies.transfer.tune_controllers`: on one scenario distribution
(default: corridors, aggressiveness 1.0, 10 s, where the defaults fail now and then), tunes each
controller's gains (``--parameters all``: every continuous gain it reads) on a training set by
gradients through whole rollouts (the QP controllers through their unrolled interior-point
iterations), keeps the best on a validation set, and evaluates defaults and tuned gains on held-out
scenarios of the kinematic tier (``--n-test``) and of the C MuJoCo tier (the first ``--n-mujoco``
of them). Writes ``controllers.json`` (success with 95 % Wilson intervals, the scenarios only one
of the two gains succeeds in, the surrogate loss), ``controllers.png`` and one folder per
controller. An interrupted run resumes where it stopped.

With ``--mujoco-iterations G``, each controller is then tuned through the dynamics tier: G CMA-ES
generations on C MuJoCo rollouts of the same training scenarios, from its kinematic-tuned gains
(``--mujoco-parameters``, default W, K, alpha_max), and the result is evaluated on the same C MuJoCo
held-out scenarios beside the defaults and the kinematic-tuned gains.

With ``--seeds 0,1,2``, each seed (its own training, validation and held-out scenarios) runs into
``OUT/seed<s>/``, and the seeds are pooled into ``controllers_seeds.json`` and ``.png``: success over
every seed's held-out scenarios (95 % Wilson), the loss averaged over seeds, and the tuned loss
minus the defaults' paired by seed (95 % t interval).

With ``--pareto``, instead: each controller tuned once per weighting of the loss's speed term
(``--speed-weights``), and every tuned set and the defaults placed by held-out unsafe rate,
5th-percentile clearance and speed ratio (``pareto.json``, ``pareto.png``).
"""

import sys

from jaxmobman.studies.tune_controllers import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/tune_controllers.py"))
