"""``python experiments/scenario_gradients.py``: the study ``jaxmobman study scenario_gradients``
(:func:`jaxmobman.studies.gradient_spread.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.gradient_spread import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/scenario_gradients.py"))
