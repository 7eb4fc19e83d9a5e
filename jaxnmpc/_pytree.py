"""A frozen dataclass registered as a pytree, with static fields by annotation.

Fields annotated `jax.Array` (or anything but a plain int / bool / str / tuple type) are leaves;
fields listed in `static` are aux data: changing one recompiles, as a change of shape must.
Unflattening bypasses `__init__`, so construction-time validation runs only when a user builds
an instance, never when JAX rebuilds one from tracers or perturbed leaves.
"""

from __future__ import annotations

import dataclasses

import jax


def pytree_dataclass(cls=None, *, static: tuple[str, ...] = ()):
    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True)(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        leaves = [n for n in names if n not in static]

        def flatten_with_keys(obj):
            children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaves]
            return children, tuple(getattr(obj, n) for n in static)

        def unflatten(aux, children):
            obj = object.__new__(cls)
            for n, v in zip(leaves, children, strict=True):
                object.__setattr__(obj, n, v)
            for n, v in zip(static, aux, strict=True):
                object.__setattr__(obj, n, v)
            return obj

        def flatten(obj):
            return [getattr(obj, n) for n in leaves], tuple(getattr(obj, n) for n in static)

        jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)

        def replace(self, **changes):
            """A copy with some fields changed. Like unflattening it skips validation, so it
            also serves for batched or time-stacked fields (an Obstacles over a horizon)."""
            unknown = set(changes) - set(names)
            if unknown:
                raise TypeError(f"{cls.__name__}.replace: unknown fields {sorted(unknown)}")
            obj = object.__new__(cls)
            for n in names:
                object.__setattr__(obj, n, changes[n] if n in changes else getattr(self, n))
            return obj

        cls.replace = replace
        return cls

    return wrap if cls is None else wrap(cls)
