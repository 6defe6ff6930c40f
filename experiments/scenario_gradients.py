"""How the scenarios' gradients of the tuning loss spread, and what a minibatch of them sees.

    python experiments/scenario_gradients.py --out runs/scenario_gradients [--n 256] [--horizon 1000]
        [--parameters all] [--batch-size 32] [--quantiles 0.5,0.9] [--gains FILE] [--float64]

Computes, for ``--n`` training scenarios of ``--seed`` (the ``jaxmobman tune`` training set of that
seed), each scenario's loss and its gradient with respect to the tuned log-gains, and reports
(:func:`jaxmobman.studies.gradient_spread.gradient_spread`) how heavy-tailed their norms are, and how well a
minibatch of ``--batch-size`` points where the whole set does: for the gradient of the minibatch's
mean loss and for the clipped mean (``jaxmobman tune --clip-scenarios Q``) at each quantile.
``--float64`` recomputes the same scenarios in float64 and reports how far the float32 gradients
are from them (:func:`~jaxmobman.studies.gradient_spread.precision_gap`). Writes ``report.json`` and
``scenario_gradients.png``.
"""

import sys

from jaxmobman.studies.gradient_spread import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/scenario_gradients.py"))
