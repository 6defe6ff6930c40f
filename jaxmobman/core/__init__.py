"""Numerics, pytree dataclasses, checks, trig, the small QP solver (jax/numpy only)."""
