"""``python experiments/tune_compare.py``: the study ``jaxmobman study tune_compare``
(:func:`jaxmobman.studies.tuning_seeds.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.tuning_seeds import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/tune_compare.py"))
