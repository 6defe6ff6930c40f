"""``python experiments/compare_controllers.py``: the study ``jaxmobman study compare_controllers``
(:func:`jaxmobman.studies.compare.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.compare import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/compare_controllers.py"))
