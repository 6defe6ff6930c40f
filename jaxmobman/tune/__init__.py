"""Gain tuning: loss, parameters, problem, methods, the runner."""
