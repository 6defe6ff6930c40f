"""Sweeps under their earlier name: they now live in :mod:`jaxmobman.eval.sweep`. Kept for one release."""

from jaxmobman.eval.sweep import SweepConfig, factorial_sweep, format_summary, load_sweep, run_sweep, scenarios_at

__all__ = ["SweepConfig", "factorial_sweep", "format_summary", "load_sweep", "run_sweep", "scenarios_at"]
