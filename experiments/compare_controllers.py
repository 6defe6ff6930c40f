"""The controller comparison: the paper's scheme (2006 form and fixed), the whole-body QP and the
paper's command certified by the QP, on the same robot, operators and obstacle fields.

    python experiments/compare_controllers.py --out runs/compare              # the full study
    python experiments/compare_controllers.py --out runs/compare --n 512 --factorial-n 0 --hard-n 0 --mujoco-n 0

A thin wrapper of :mod:`jaxmobman.studies.compare`. For every controller of ``--controllers``: a sweep of the
same ``--n`` random scenarios (seed ``--seed``); the obstacle density x aggressiveness factorial
(``--factorial-n`` a cell); the hard fields of :data:`jaxmobman.studies.ablation.HARD_GENERATORS`
(``--hard-n`` each); ``--mujoco-n`` scenarios on the C MuJoCo tier; the tracking RMSE over the
scenarios every controller succeeds on; each controller's typical failure replayed (gallery.png).
Writes ``table.md``, ``results.json``, ``comparison.png``, ``gallery.png``, ``factorial.md``,
``hard.md``, ``mujoco.md`` and their JSON. An interrupted run resumes where it stopped.
"""

import sys

from jaxmobman.studies.compare import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/compare_controllers.py"))
