"""SciPy SLSQP with exact JAX gradients (float64, jitted): the reference point."""

from __future__ import annotations

import time

import jax
import numpy as np

from jaxnmpc import nmpc
from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import f64
from jaxnmpc.params import ArmParams

MAX_ITER = 200
FTOL = 1e-10


def make(config: nmpc.NMPCConfig, problems, log=print) -> Peer:
    """Build (jit and compile on problem 0) in float64, whatever the caller's setting."""
    with jax.enable_x64(True):
        return _make(config, problems)


def _make(config: nmpc.NMPCConfig, problems) -> Peer:
    import scipy.optimize as so

    t0 = time.perf_counter()
    params = f64(ArmParams.paper())
    cfg = f64(config)
    Nc = config.Nc

    def flat_cost(u, x0, d, o):
        return nmpc.cost(cfg, params, u.reshape(Nc, 4), x0, d, o)

    def cons(u, x0, d, o):
        pred = nmpc.predict(cfg, params, u.reshape(Nc, 4), x0, d, o)
        return -nmpc.constraints(cfg, pred).reshape(-1)

    f, g = jax.jit(flat_cost), jax.jit(jax.grad(flat_cost))
    c, cj = jax.jit(cons), jax.jit(jax.jacfwd(cons))
    lo = np.tile(np.asarray(config.v_min, float), Nc)
    hi = np.tile(np.asarray(config.v_max, float), Nc)
    bounds = list(zip(lo, hi, strict=True))
    u0 = np.zeros(4 * Nc)
    for fn in (f, g, c, cj):  # compile outside the timing
        jax.block_until_ready(fn(u0, *f64(problems.at(0))))

    def solve(problems, i, state):
        data = f64(problems.at(i))
        u = u0 if state is None else state
        r = so.minimize(lambda u: float(f(u, *data)), u, method="SLSQP",
                        jac=lambda u: np.asarray(g(u, *data)), bounds=bounds,
                        constraints=[{"type": "ineq", "fun": lambda u: np.asarray(c(u, *data)),
                                      "jac": lambda u: np.asarray(cj(u, *data))}],
                        options={"maxiter": MAX_ITER, "ftol": FTOL})
        u = np.clip(r.x, lo, hi)
        return u.reshape(Nc, 4), bool(r.success), u

    return Peer("slsqp", "SciPy SLSQP, exact JAX gradients", solve, time.perf_counter() - t0)
