"""SciPy SLSQP with exact JAX gradients (float64, jitted): the reference point of the benchmark,
and the tests' independent check of the solver's optima."""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np

from jaxnmpc import compiler, nmpc
from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import f64
from jaxnmpc.params import ArmParams

__all__ = ["box", "FTOL", "Functions", "functions", "make", "MAX_ITER", "minimize"]

MAX_ITER = 200
FTOL = 1e-10


class Functions(NamedTuple):
    """Jitted functions of the flat moves u (Nc * 4,), each called as fn(config, u, x0, desired,
    obstacles): the problem is an argument, so one compile serves every problem of one shape.
    The cost and the constraints share one prediction, and their derivatives one forward-mode
    pass in the 8 moves (measured here, float64: 0.32 ms against 0.69 ms for the two values
    apart, 0.91 ms against 1.46 ms for the gradient by reverse mode and the Jacobian apart)."""

    # ((), (Np * (8 + P),)): eq. (5), and g(u) >= 0 in SciPy's sign (`nmpc.constraints`:
    # P = `nmpc.pair_count` link-obstacle pairs per step)
    values: object
    derivatives: object  # ((Nc * 4,), (Np * (8 + P), Nc * 4)): their derivatives in u


def functions(params: ArmParams) -> Functions:
    def values(config, u, x0, d, o):
        U = u.reshape(config.Nc, 4)
        pred = nmpc.predict(config, params, U, x0, d, o)
        return nmpc.prediction_cost(config, pred, U), -nmpc.constraints(config, pred).reshape(-1)

    return Functions(compiler.jit(values), compiler.jit(jax.jacfwd(values, argnums=1)))


def box(config: nmpc.NMPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """The voltage bounds (7) of the flat moves: (lo, hi), each (Nc * 4,)."""
    return (np.tile(np.asarray(config.v_min, float), config.Nc),
            np.tile(np.asarray(config.v_max, float), config.Nc))


def minimize(fns: Functions, config: nmpc.NMPCConfig, u0, data, ftol=FTOL, maxiter=MAX_ITER):
    """One SLSQP run from u0 (Nc * 4,) on the problem data (x0, desired, obstacles); SciPy's
    OptimizeResult."""
    import scipy.optimize as so

    def memo(fn):  # SciPy asks for the cost and the constraints (or their derivatives) apart
        last = {}

        def at(u):
            key = u.tobytes()
            if key not in last:
                last.clear()
                last[key] = tuple(np.asarray(v) for v in fn(config, u, *data))
            return last[key]
        return at

    value, derivative = memo(fns.values), memo(fns.derivatives)
    return so.minimize(
        lambda u: float(value(u)[0]), u0, method="SLSQP", jac=lambda u: derivative(u)[0],
        bounds=list(zip(*box(config), strict=True)),
        constraints=[{"type": "ineq", "fun": lambda u: value(u)[1],
                      "jac": lambda u: derivative(u)[1]}],
        options={"maxiter": maxiter, "ftol": ftol})


def make(config: nmpc.NMPCConfig, problems, log=print) -> Peer:
    """Build (jit and compile on problem 0) in float64, whatever the caller's setting."""
    with jax.enable_x64(True):
        return _make(config, problems)


def _make(config: nmpc.NMPCConfig, problems) -> Peer:
    t0 = time.perf_counter()
    fns = functions(f64(ArmParams.paper()))
    cfg = f64(config)
    lo, hi = box(config)
    u0 = np.zeros(4 * config.Nc)
    for fn in fns:  # compile outside the timing
        jax.block_until_ready(fn(cfg, u0, *f64(problems.at(0))))

    def solve(problems, i, state):
        r = minimize(fns, cfg, u0 if state is None else state, f64(problems.at(i)))
        u = np.clip(r.x, lo, hi)
        return u.reshape(config.Nc, 4), bool(r.success), u

    return Peer("slsqp", "SciPy SLSQP, exact JAX gradients", solve, time.perf_counter() - t0)
