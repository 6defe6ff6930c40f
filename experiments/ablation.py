"""Ablation of the controller's fixes on the same scenarios, and the density x aggressiveness factorial.

    python experiments/ablation.py --out runs/ablation            # 4096 scenarios, 18 variants, ~6 min
    python experiments/ablation.py --out runs/ablation --n 512     # a quick look

A thin wrapper of :mod:`jaxmobman.studies.ablation`: the 2006 form, each fix alone, every fix and every fix
but one, each a sweep of the same ``--n`` scenarios (seed ``--seed``); then the obstacle density x
aggressiveness factorial for the 2006 form and the default (``--factorial-n`` scenarios a cell), and
both on operators and fields well beyond the generator's defaults (``--hard-n`` scenarios each,
:data:`jaxmobman.studies.ablation.HARD_GENERATORS`; ``hard.md``).
Writes ``results.json``, ``table.md``, ``factorial.json``, ``factorial.md``, ``ablation.png`` and
``factorial_<form>.png``. An interrupted run resumes where it stopped.
"""

import sys

from jaxmobman.studies.ablation import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/ablation.py"))
