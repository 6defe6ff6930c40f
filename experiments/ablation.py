"""``python experiments/ablation.py``: the study ``jaxmobman study ablation``
(:func:`jaxmobman.studies.ablation.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.ablation import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/ablation.py"))
