"""Metrics, statistics, sweeps, sim-to-sim comparison."""
