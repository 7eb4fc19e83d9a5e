"""A frozen dataclass registered as a pytree, with static fields by annotation; and the one
all-finite test of a pytree.

A field annotated `int`, `bool` or `str` is static (aux data): changing it recompiles, as a
change of shape or of a loop count must. Every other field (`jax.Array`, a nested pytree) is a
leaf, traced. Unflattening bypasses `__init__`, so construction-time validation runs only when a
user builds an instance, never when JAX rebuilds one from tracers or perturbed leaves.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

STATIC_TYPES = ("int", "bool", "str")


def all_finite(*trees) -> jax.Array:
    """() bool: every leaf of every tree finite (the one test of a result before it is kept)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(trees)]))


def static_fields(cls) -> tuple[str, ...]:
    """The names of a dataclass's static fields: those annotated int, bool or str."""
    return tuple(f.name for f in dataclasses.fields(cls)
                 if (f.type if isinstance(f.type, str) else f.type.__name__) in STATIC_TYPES)


def pytree_dataclass(cls):
    """`cls` as a frozen dataclass registered as a pytree, with a `replace(**changes)` method."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    static = static_fields(cls)
    leaves = [n for n in names if n not in static]

    def build(values: dict):
        obj = object.__new__(cls)
        for n, v in values.items():
            object.__setattr__(obj, n, v)
        return obj

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaves]
        return children, tuple(getattr(obj, n) for n in static)

    def flatten(obj):
        return [getattr(obj, n) for n in leaves], tuple(getattr(obj, n) for n in static)

    def unflatten(aux, children):
        return build({**dict(zip(leaves, children, strict=True)),
                      **dict(zip(static, aux, strict=True))})

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)

    def replace(self, **changes):
        """A copy with some fields changed. Like unflattening it skips validation, so it also
        serves for batched or time-stacked fields (an Obstacles over a horizon)."""
        unknown = set(changes) - set(names)
        if unknown:
            raise TypeError(f"{cls.__name__}.replace: unknown fields {sorted(unknown)}")
        return build({n: changes[n] if n in changes else getattr(self, n) for n in names})

    cls.replace = replace
    return cls
