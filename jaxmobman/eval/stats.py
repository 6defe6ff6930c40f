"""Statistics and their text: rates, intervals."""

from __future__ import annotations


def format_rate(steps_per_s: float) -> str:
    """``"3.71 M steps/s"`` or ``"62.8 K steps/s"``."""
    if steps_per_s >= 1e6:
        return f"{steps_per_s / 1e6:.2f} M steps/s"
    return f"{steps_per_s / 1e3:.1f} K steps/s"
