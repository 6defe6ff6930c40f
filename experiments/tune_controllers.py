"""``python experiments/tune_controllers.py``: the study ``jaxmobman study tune_controllers``
(:func:`jaxmobman.studies.tune_controllers.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.tune_controllers import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/tune_controllers.py"))
