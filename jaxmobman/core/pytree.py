"""Pytree dataclasses: traced leaves and static fields."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

# --------------------------------------------------------------------------------------------------
# Pytree dataclasses
# --------------------------------------------------------------------------------------------------


def static_field(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A dataclass field that is part of the treedef (hashable configuration), not a leaf."""
    metadata = dict(kwargs.pop("metadata", {}), static=True)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def pytree_dataclass(cls: type) -> type:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree.

    Fields are leaves unless declared with :func:`static_field`. Unflattening bypasses
    ``__init__``/``__post_init__``, so validation in ``__post_init__`` runs only when a user
    builds the object, never on the tracers or placeholders JAX puts in its leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    leaf_names = tuple(f.name for f in fields if not f.metadata.get("static"))
    static_names = tuple(f.name for f in fields if f.metadata.get("static"))

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaf_names]
        return children, tuple(getattr(obj, n) for n in static_names)

    def unflatten(aux, leaves):
        obj = object.__new__(cls)
        for name, value in zip(leaf_names, leaves):
            object.__setattr__(obj, name, value)
        for name, value in zip(static_names, aux):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten)

    def replace(self, **changes):
        """A copy with some fields changed (validated like a new object)."""
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls
