"""What every solver of the comparison is to the benchmark: a name, a per-problem solve that
can be warm-started, and its build time."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

__all__ = ["Peer"]


class Peer(NamedTuple):
    """A solver driven one problem at a time on the host.

    solve(problems, i, state) -> (U (Nc, 4) float64, success: bool | None, state): problem i of
    a `problems.Problems`; state is None for a cold start (U = 0), else what the previous solve
    returned (its primal and dual solution). success is the solver's own verdict (None: it gives
    none); the referee judges every U apart.
    """

    key: str
    label: str
    solve: Callable[[Any, int, Any], tuple]
    build_s: float
    x64: bool = True  # run under jax.enable_x64 (the float64 references)
    notes: str = ""
