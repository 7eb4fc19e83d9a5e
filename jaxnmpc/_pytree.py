"""A frozen dataclass registered as a pytree whose fields declare their kind; and the one
all-finite test of a pytree.

Each field is either static (aux data: changing it recompiles, as a change of shape or of a
loop count must) or a leaf (traced: sweeps, sensitivities and tuning change it without
recompiling). A field says which with `static(...)` or `leaf(...)`, which also carry the rules
its value must meet (choices, a minimum, a shape, a sign); the construction-time checks are
derived from them. A field without either is inferred from its annotation, and only from one
that leaves no doubt: `int`, `bool` or `str` is static; `jax.Array` or another class of this
kind is a leaf; anything else (`int | None`, a `Literal`) is an error at class definition.

Validation runs when an instance is built or `replace`d with concrete values, never when JAX
rebuilds one from tracers or perturbed leaves (unflattening bypasses `__init__`); a batched or
time-stacked instance, whose leaves carry extra leading axes, is changed by `replace_stacked`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxnmpc._validate import as_array, check, check_int, positive_float

__all__ = ["all_finite", "LEAF", "leaf", "LEAF_ANNOTATIONS", "leaf_fields", "pytree_dataclass",
           "STATIC", "static", "STATIC_ANNOTATIONS", "static_fields"]

STATIC, LEAF = "static", "leaf"
STATIC_ANNOTATIONS = ("int", "bool", "str")
LEAF_ANNOTATIONS = ("jax.Array",)
_PYTREE_CLASSES: set[str] = set()  # names of the classes built here: leaves where annotated


def static(default=dataclasses.MISSING, *, choices: tuple | None = None,
           minimum: int | None = None, positive: bool = False):
    """A static field: one of `choices` (a str), an int >= `minimum`, or (`positive`) a finite
    float > 0, for a number the program's structure depends on (a sampling period, which the
    scene's samples are made at): it recompiles when changed and cannot be traced."""
    return dataclasses.field(default=default, metadata=dict(kind=STATIC, choices=choices,
                                                            minimum=minimum, positive=positive))


def leaf(default=dataclasses.MISSING, *, shape: tuple | None = None, positive: bool = False,
         nonnegative: bool = False):
    """A traced field. With a `shape`, a concrete value is converted to a float array and must
    have that shape, be finite, and be > 0 (`positive`) or >= 0 (`nonnegative`) throughout."""
    return dataclasses.field(default=default, metadata=dict(kind=LEAF, shape=shape,
                                                            positive=positive,
                                                            nonnegative=nonnegative))


def all_finite(*trees) -> jax.Array:
    """() bool: every leaf of every tree finite (the one test of a result before it is kept)."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(trees)]))


def _kind(cls, f: dataclasses.Field) -> str:
    if "kind" in f.metadata:
        return f.metadata["kind"]
    annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", repr(f.type))
    if annotation in STATIC_ANNOTATIONS:
        return STATIC
    if annotation in LEAF_ANNOTATIONS or annotation in _PYTREE_CLASSES:
        return LEAF
    raise TypeError(f"{cls.__name__}.{f.name}: the annotation {annotation!r} does not say "
                    f"whether the field is static or a traced leaf; declare it with "
                    f"static(...) or leaf(...)")


def static_fields(cls) -> tuple[str, ...]:
    """The names of `cls`'s static fields, in order."""
    return tuple(f.name for f in dataclasses.fields(cls) if _kind(cls, f) == STATIC)


def leaf_fields(cls, shape: tuple | None = None) -> tuple[str, ...]:
    """The names of `cls`'s traced fields, in order; with `shape`, only those declared with it."""
    return tuple(f.name for f in dataclasses.fields(cls) if _kind(cls, f) == LEAF
                 and (shape is None or f.metadata.get("shape") == shape))


def _check_declared(obj) -> None:
    """The rules the fields declare, on a concrete instance (tracers pass)."""
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        rules, value = f.metadata, getattr(obj, f.name)
        if rules.get("kind") == STATIC:
            if rules["choices"] is not None and value not in rules["choices"]:
                raise ValueError(f"{name}.{f.name}: expected one of {rules['choices']}, "
                                 f"got {value!r}")
            if rules["minimum"] is not None:
                check_int(f"{name}.{f.name}", value, rules["minimum"])
            if rules["positive"]:
                object.__setattr__(obj, f.name, positive_float(f"{name}.{f.name}", value))
        elif rules.get("kind") == LEAF and rules["shape"] is not None:
            value = as_array(value)
            object.__setattr__(obj, f.name, value)
            check(f"{name}.{f.name}", value, shape=rules["shape"], positive=rules["positive"],
                  nonnegative=rules["nonnegative"])


def pytree_dataclass(cls):
    """`cls` as a frozen dataclass registered as a pytree, with `replace(**changes)` (validated)
    and `replace_stacked(**changes)` (for batched or time-stacked instances, not validated).
    The checks its fields declare run before the class's own `__post_init__` (cross-field
    rules)."""
    own_post_init = cls.__dict__.get("__post_init__")

    def __post_init__(self):
        _check_declared(self)
        if own_post_init is not None:
            own_post_init(self)

    cls.__post_init__ = __post_init__
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    static_names = static_fields(cls)
    leaves = [n for n in names if n not in static_names]

    def build(values: dict):
        obj = object.__new__(cls)
        for n, v in values.items():
            object.__setattr__(obj, n, v)
        return obj

    def flatten_with_keys(obj):
        children = [(jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaves]
        return children, tuple(getattr(obj, n) for n in static_names)

    def flatten(obj):
        return [getattr(obj, n) for n in leaves], tuple(getattr(obj, n) for n in static_names)

    def unflatten(aux, children):
        return build({**dict(zip(leaves, children, strict=True)),
                      **dict(zip(static_names, aux, strict=True))})

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)

    def _known(changes):
        unknown = set(changes) - set(names)
        if unknown:
            raise TypeError(f"{cls.__name__}.replace: unknown fields {sorted(unknown)}")

    def replace(self, **changes):
        """A copy with some fields changed, checked as a new instance is."""
        _known(changes)
        return dataclasses.replace(self, **changes)

    def replace_stacked(self, **changes):
        """A copy with some fields changed and no checks: for an instance whose leaves carry
        leading batch or time axes (a batch of scenes, an Obstacles over a horizon)."""
        _known(changes)
        return build({n: changes[n] if n in changes else getattr(self, n) for n in names})

    cls.replace = replace
    cls.replace_stacked = replace_stacked
    _PYTREE_CLASSES.add(cls.__name__)
    return cls
