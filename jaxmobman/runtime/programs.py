"""Every cache of traced or compiled programs this process holds, in one registry.

The package keeps programs in memory so that work done again (each validation of a tuning run,
each chunk of a sweep) is not traced or compiled again: functions of static arguments memoised
with :func:`kept`, and the tables of :mod:`jaxmobman.sim.batching` (programs compiled ahead of
time) and :mod:`jaxmobman.runtime.program_cache` (programs loaded from disk), registered with
:func:`register`. :func:`clear` drops them all, and JAX's own caches: a long study that compiles
new programs for every controller and loss calls it between runs (kept, their machine code
exhausted this machine's memory maps after a dozen tuning runs in one process); the persistent
compilation cache makes the recompilations that follow cheap."""

from __future__ import annotations

import functools
from collections.abc import Callable

_CACHES: dict[str, tuple[Callable[[], None], Callable[[], int]]] = {}


def register(name: str, clear: Callable[[], None], size: Callable[[], int]) -> None:
    """Add a cache to the registry: ``clear()`` empties it, ``size()`` counts what it holds."""
    _CACHES[name] = (clear, size)


def kept(maxsize: int) -> Callable[[Callable], Callable]:
    """``functools.lru_cache(maxsize)``, registered: a memoised program factory :func:`clear` empties."""

    def wrap(fn: Callable) -> Callable:
        cached = functools.lru_cache(maxsize=maxsize)(fn)
        register(f"{fn.__module__}.{fn.__qualname__}", cached.cache_clear, lambda: cached.cache_info().currsize)
        return cached

    return wrap


def sizes() -> dict[str, int]:
    """How many programs each registered cache holds now."""
    return {name: size() for name, (_, size) in _CACHES.items()}


def clear() -> None:
    """Drop every program held in memory: each registered cache's, and JAX's own."""
    import jax

    for clear_one, _ in _CACHES.values():
        clear_one()
    jax.clear_caches()
