"""Construction-time checks shared by the configuration pytrees.

The checks run only on concrete values: inside `jit`, `vmap` or `grad` the leaves are tracers
(or whatever a tree utility puts there), and a pytree must unflatten without complaint.
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_array", "check", "check_int", "concrete", "positive_float"]


def concrete(value) -> np.ndarray | None:
    """`value` as a NumPy array when it holds concrete numbers, else None (a tracer, a sentinel)."""
    if isinstance(value, bool) or value is None:
        return None
    try:
        arr = np.asarray(value)
    except Exception:  # tracers refuse conversion; that is the point
        return None
    if arr.dtype.kind not in "fiu":
        return None
    return arr


def check(name: str, value, *, shape=None, positive=False, nonnegative=False, finite=True):
    """Raise ValueError naming `name` if a concrete `value` breaks a stated rule."""
    arr = concrete(value)
    if arr is None:
        return
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()}")
    if positive and not np.all(arr > 0):
        raise ValueError(f"{name}: must be > 0, got {arr.tolist()}")
    if nonnegative and not np.all(arr >= 0):
        raise ValueError(f"{name}: must be >= 0, got {arr.tolist()}")


def as_array(value):
    """Lists, tuples, NumPy arrays and Python numbers become float arrays, and a weakly typed JAX
    array (`jnp.asarray(1.0)`) a strongly typed one of its dtype: a weak type is part of a
    compiled program's signature, so `Q=2.0` and `Q=jnp.asarray(2.0)` would otherwise compile
    twice. The rest (tracers among it) is unchanged."""
    import jax
    import jax.numpy as jnp

    if isinstance(value, (list, tuple, float, int, np.ndarray)) and not isinstance(value, bool):
        return jnp.asarray(value, dtype=jnp.result_type(float))
    if isinstance(value, jax.Array) and not isinstance(value, jax.core.Tracer) and value.weak_type:
        return jnp.asarray(value, value.dtype)
    return value


def check_int(name: str, value, minimum: int) -> None:
    """Raise ValueError naming `name` unless `value` is an int >= minimum (a static field)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")


def positive_float(name: str, value) -> float:
    """`value` as a Python float, or ValueError naming `name` unless it is one concrete, finite
    number > 0 (a static field: a traced value cannot be one)."""
    arr = None if isinstance(value, bool) else concrete(value)
    if arr is None or arr.shape != () or not np.isfinite(arr) or not arr > 0:
        raise ValueError(f"{name}: expected one concrete number > 0 (a static field: it cannot "
                         f"be traced, swept or differentiated; make one instance per value), "
                         f"got {value!r}")
    return float(arr)
