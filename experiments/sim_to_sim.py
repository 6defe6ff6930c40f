"""``python experiments/sim_to_sim.py``: the study ``jaxmobman study sim_to_sim``
(:func:`jaxmobman.studies.sim_to_sim.main`); ``--help`` says what it does and lists its flags."""

import sys

from jaxmobman.studies.sim_to_sim import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/sim_to_sim.py"))
