"""The XLA options this library compiles its programs with, and `jit`: `jax.jit` with them.

On the CPU, jaxlib's fusion emitters (its default kernel generators since 0.9) spend most of a
closed loop's compilation, and most of its memory, on this library's programs: thousands of
small fusions of 4- to 8-element arrays. XLA's former emitters
(`xla_cpu_use_fusion_emitters=False`) compile them in about 60% of the time at half the peak
memory, and run them within a few per cent (docs/cache.md, "XLA's fusion emitters").

`options()` is that option where the default backend is the CPU and this jaxlib accepts it
(asked once, by compiling a one-op program), else nothing. `JAXNMPC_XLA_DEFAULTS=1`, or an
`XLA_FLAGS` that names the option, leaves XLA's own choice. The options are part of the
persistent compilation cache's key, so a program compiled with them is never loaded for one
compiled without.

A program the user jits around the library's functions (`jax.jit(closed_loop.simulate)`) is
compiled with the user's options; `jaxnmpc.compiler.jit` in its place gives it these (for a
top-level program: `jit`).
"""

from __future__ import annotations

import functools
import os

import jax

__all__ = ["accepted_options", "CPU_OPTIONS", "ENV", "jit", "options"]

ENV = "JAXNMPC_XLA_DEFAULTS"  # set (to anything but "" or "0"): compile with XLA's defaults
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def accepted_options() -> tuple:
    if os.environ.get(ENV, "") not in ("", "0") or jax.default_backend() != "cpu":
        return ()
    flags = os.environ.get("XLA_FLAGS", "")
    chosen = {k: v for k, v in CPU_OPTIONS.items() if k not in flags}  # the user's flag wins
    if not chosen:
        return ()
    try:
        jax.jit(lambda x: x + 1, compiler_options=chosen).lower(0.0).compile()
    except jax.errors.JaxRuntimeError:  # "No such compile option": a jaxlib without it
        return ()
    return tuple(chosen.items())


def options() -> dict:
    """The XLA compile options of the library's programs on this backend (a new dict)."""
    return dict(accepted_options())


def jit(fn, **kwargs):
    """`jax.jit(fn, **kwargs)`, compiled with `options()` (decided when `jit` is called, which
    starts JAX's backend: call it where a program is about to be built, not at import).

    For top-level programs only: JAX refuses compile options on a jit that runs inside another
    jit or under a transformation (`jax.grad(jit(f))` raises a ValueError), so transform
    inside it, `jit(jax.grad(f))`, and use `jax.jit` for functions that others transform."""
    return jax.jit(fn, compiler_options=options() or None, **kwargs)
