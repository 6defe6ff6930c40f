"""Runtime set-up: host devices, XLA flags, the compilation cache."""

from __future__ import annotations

import os


def configure_host_devices(count: int | None = None) -> int | None:
    """Give JAX one CPU device per core (up to 8), so the scenario axis is sharded over every core.

    One XLA CPU device runs on one core. This sets ``jax_num_cpu_devices``, which works only before
    JAX runs its first operation: it does nothing once JAX has started, or when ``XLA_FLAGS``
    already sets ``--xla_force_host_platform_device_count``. ``JAXMOBMAN_HOST_DEVICES`` overrides
    the count (``1`` keeps a single device). Results do not depend on the count. Returns the
    count set, or None.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if count is None:
        env = os.environ.get("JAXMOBMAN_HOST_DEVICES")
        if env is not None:
            try:
                count = int(env)
            except ValueError:
                count = 0
            if count < 1:
                raise SystemExit(f"JAXMOBMAN_HOST_DEVICES = {env!r}: expected an integer >= 1")
        else:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
            count = min(cores, 8)
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # JAX has already run something in this process
        return None
    return count


def configure_runtime() -> None:
    """What every command sets before JAX starts, for a notebook or a script: one device per core
    (:func:`configure_host_devices`) and the persistent compilation cache
    (:func:`jaxmobman.runtime.compile_cache.enable`)."""
    from jaxmobman.runtime import compile_cache

    configure_host_devices()
    compile_cache.enable()


#: XLA flag that makes MJX on CPU several times faster and slows the kinematic tier a little
#: (``make bench-dynamics``, ``benchmarks/dynamics.py``, measures both), so it is set for ``--tier mjx`` only.
MJX_XLA_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def configure_xla_for_mjx() -> bool:
    """Add :data:`MJX_XLA_FLAG` to ``XLA_FLAGS`` unless it is set already (before JAX starts)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {MJX_XLA_FLAG}".strip()
    return True
