"""Sim-to-sim report: the same scenarios and gains on the kinematic tier and the dynamics tiers.

    python experiments/sim_to_sim.py --out runs/sim_to_sim [--n 256] [--tiers kinematic,mujoco,mjx]

A thin wrapper of :func:`jaxmobman.eval.sim_to_sim.compare_tiers`: draws ``--n`` random scenarios of
``--horizon`` steps from ``--seed`` (the sweep's generator), runs them on every tier with the same
gains, and writes ``report.json`` (rates side by side, end-effector deviation, lag, slip, timings)
and ``dynamics_gap.png``.
"""

import sys

from jaxmobman.studies.sim_to_sim import main

if __name__ == "__main__":
    sys.exit(main(prog="python experiments/sim_to_sim.py"))
