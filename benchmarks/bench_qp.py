"""The SQP's QP: today's interior point (`jaxnmpc.qp`) against the first-order alternative the
design card names, an augmented-Lagrangian splitting with the box by projection (ADMM in OSQP's
form), on the QPs the solver meets (docs/nmpc.md, "The QP").

The QPs are captured from bench_nmpc's problems, at the zero warm start and at the solution,
in float64; the reference is the interior point run to 60 iterations. Accuracy is the largest
error of the step (in half voltage ranges) against it; times are float32, per QP.
Run: python benchmarks/bench_qp.py [--problems 256]
"""

from __future__ import annotations

import argparse
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed
from bench_nmpc import problems

from jaxnmpc import compiler, nmpc, qp, solver
from jaxnmpc.params import ArmParams

REFERENCE_ITERATIONS = 60
ADMM_ITERATIONS = (50, 200, 800)
ADMM_RHO = 0.1  # the best of 1e-3, 1e-2 and 0.1 measured on these QPs
ADMM_SIGMA = 1e-6  # OSQP's defaults
ADMM_RELAXATION = 1.6
FIELDS = ("H", "g", "G", "h", "lo", "hi", "nu")


class _Split(NamedTuple):
    x: jax.Array  # (n,) the QP's variables
    zb: jax.Array  # (n,) their copy in the box
    zg: jax.Array  # (m,) G x's copy, elastic above h
    yb: jax.Array  # (n,) multipliers of x = zb
    yg: jax.Array  # (m,) multipliers of G x = zg


def admm(H, g, G, h, lo, hi, nu, iterations: int):
    """The elastic box QP of `jaxnmpc.qp.solve` by ADMM: x = zb in the box (a projection),
    G x = zg with the l1 price nu above h (its proximal map in closed form), the x-step
    preconditioned exactly by H (one n x n inverse per QP), after a Jacobi scaling of H and
    unit rows of G. Returns the step x (n,), in the box."""
    scale = 1.0 / jnp.maximum(jnp.max(jnp.abs(jnp.diag(H))), jnp.max(jnp.abs(g)))
    d = 1.0 / jnp.sqrt(jnp.diag(H) * scale)  # x = d * y
    Hs = scale * d[:, None] * H * d[None, :]
    Gs = G * d[None, :]
    norm = qp.row_norms(Gs)
    Gs, hs, nus = Gs / norm[:, None], h / norm, scale * nu * norm
    gs, los, his = scale * d * g, lo / d, hi / d
    n = g.size
    eye = jnp.eye(n, dtype=g.dtype)
    inverse = jnp.linalg.inv(Hs + (ADMM_SIGMA + ADMM_RHO) * eye + ADMM_RHO * Gs.T @ Gs)
    a = ADMM_RELAXATION

    def step(_, s: _Split) -> _Split:
        xt = inverse @ (ADMM_SIGMA * s.x - gs + ADMM_RHO * s.zb - s.yb
                        + Gs.T @ (ADMM_RHO * s.zg - s.yg))
        vb = a * xt + (1 - a) * s.zb
        vg = a * (Gs @ xt) + (1 - a) * s.zg
        zb = jnp.clip(vb + s.yb / ADMM_RHO, los, his)
        w = vg + s.yg / ADMM_RHO
        zg = jnp.where(w <= hs, w, jnp.where(w <= hs + nus / ADMM_RHO, hs, w - nus / ADMM_RHO))
        return _Split(x=a * xt + (1 - a) * s.x, zb=zb, zg=zg,
                      yb=s.yb + ADMM_RHO * (vb - zb), yg=s.yg + ADMM_RHO * (vg - zg))

    x0 = jnp.clip(jnp.zeros_like(gs), los, his)
    start = _Split(x=x0, zb=x0, zg=Gs @ x0, yb=jnp.zeros_like(gs), yg=jnp.zeros_like(hs))
    return d * jax.lax.fori_loop(0, iterations, step, start).zb


def capture(B: int) -> dict:
    """(2B, ...) float64 QPs of the SQP on B of bench_nmpc's problems: at the zero warm start
    and at the solution (with its multipliers), undamped."""
    dtype = jnp.float64
    params = ArmParams.paper().astype(dtype)
    config = nmpc.NMPCConfig.paper().astype(dtype)
    x0, desired, obstacles = jax.tree.map(
        lambda a: a.astype(dtype) if a.dtype == jnp.float32 else a,
        problems(ArmParams.paper().astype(jnp.float32), B))
    scales = solver.problem_scales(config, dtype, nmpc.constraint_rows(obstacles))
    result = compiler.jit(jax.vmap(solver.solve, in_axes=(None, None, 0, 0, 0)))(
        config, params, x0, desired, obstacles)

    def at(x0, desired, obstacles, U, lam):
        lin = solver.linearise(config, params, U, solver.Problem(x0, desired, obstacles),
                                scales, lam)
        return dict(zip(FIELDS, solver.qp_data(U, lin, scales, 0.0, scales.penalty),
                        strict=True))

    at = compiler.jit(jax.vmap(at))
    cold = at(x0, desired, obstacles, jnp.zeros_like(result.U),
              jnp.zeros_like(result.multipliers.reshape(B, -1)))
    final = at(x0, desired, obstacles, result.U, result.multipliers.reshape(B, -1))
    return {k: np.concatenate([cold[k], final[k]]) for k in FIELDS}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", type=int, default=256)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    print(machine())
    qps = capture(args.problems)
    iterations = nmpc.NMPCConfig.paper().qp_iterations
    f64 = [jnp.asarray(qps[k]) for k in FIELDS]
    reference = compiler.jit(jax.vmap(lambda *a: qp.solve(*a, REFERENCE_ITERATIONS)))(*f64).x
    methods = {f"interior point, {iterations} iterations":
               functools.partial(lambda *a, k: qp.solve(*a, k).x, k=iterations)}
    methods.update({f"ADMM, {k} iterations": functools.partial(admm, iterations=k)
                    for k in ADMM_ITERATIONS})
    m, n = qps["G"].shape[1:]  # G: the linearised constraints, (m, n) per QP
    print(f"{2 * args.problems} QPs (n = {n}, m = {m}); error of the step against the "
          f"interior point at {REFERENCE_ITERATIONS} iterations, float64, half voltage ranges")
    for name, fn in methods.items():
        err = np.max(np.abs(np.asarray(compiler.jit(jax.vmap(fn))(*f64)) - np.asarray(reference)),
                     axis=1)
        times = []
        for B in (1, 1024):
            rows = np.arange(B) % len(err)
            f32 = [jnp.asarray(qps[k][rows], jnp.float32) for k in FIELDS]
            _, t, _ = timed(compiler.jit(jax.vmap(fn)), *f32, repeats=5, number=3)
            times.append(t / B * 1e3)
        print(f"{name:32s} error median {np.median(err):.1e}, p90 {np.percentile(err, 90):.1e}"
              f", max {err.max():.1e}; float32 {times[0]:.4f} ms at B = 1, "
              f"{times[1]:.4f} ms per QP at B = 1024")


if __name__ == "__main__":
    main()
