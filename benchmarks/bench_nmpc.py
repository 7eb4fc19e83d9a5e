"""Speed of one NMPC solve at paper settings (float32): B = 1 latency, amortised batched time,
and compile time; with --split, the time of each piece of an SQP iteration (docs/nmpc.md).
Run: python benchmarks/bench_nmpc.py [--batches 1,1024] [--split]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed

from jaxnmpc import compiler, geometry, nmpc, solver
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams


def problems(params, B, seed=0):
    """B realistic problems: reachable poses, a desired path nearby, a sphere and a cube close."""
    r = np.random.default_rng(seed)
    q = r.uniform([-0.5, -0.6, -0.5, -0.5], [0.5, 0.3, 1.2, 1.0], (B, 4))
    qd = r.uniform(-1, 1, (B, 4)) * np.array([0.05, 0.05, 0.5, 0.5])
    x0 = jnp.asarray(np.concatenate([q, qd], axis=1), jnp.float32)
    tip = jax.vmap(forward_kinematics, (None, 0))(params, x0[:, :4])
    steps = jnp.arange(1, 6, dtype=jnp.float32)[None, :, None]
    desired = (tip[:, None, :] + 0.05 * jnp.asarray(r.normal(size=(B, 1, 3)), jnp.float32)
               + steps * 0.01 * jnp.asarray(r.normal(size=(B, 1, 3)), jnp.float32))
    base = geometry.Obstacles.create([geometry.Sphere(np.array([0.5, 0.0, -0.1]), 0.1)],
                                [geometry.Box(np.array([0.5, -0.4, -0.3]), np.full(3, 0.08))])
    base = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype != bool else x, base)
    centres = jnp.asarray(np.array([0.5, 0.0, -0.1]) + 0.1 * r.normal(size=(B, 1, 1, 3)),
                          jnp.float32)
    centres = jnp.broadcast_to(centres, (B, 5, 1, 3))
    obstacles = jax.vmap(
        lambda c: base.replace(spheres=base.spheres.replace_stacked(center=c)))(centres)
    return x0, desired, obstacles


def split(config, params, x0, desired, obstacles):
    """Per-problem time of the pieces of one solve at the zero warm start: the link-obstacle
    distances' joint gradients and Hessians (inside each linearisation), one whole
    linearisation, one QP, the first pass (at the warm start) and one `_iterate` (a
    linearisation, the acceptance test, a QP)."""
    dtype = x0.dtype
    rows = nmpc.constraint_rows(obstacles)  # 8 + P per horizon step
    scales = solver.problem_scales(config, dtype, rows)
    U = jnp.zeros((config.Nc, 4), dtype)
    lam = jnp.zeros(config.Np * rows, dtype)
    problem = solver.Problem

    def hessian(x0, d, o):
        states = nmpc.predict(config, params, U, x0, d, o).states
        return solver.pair_derivatives(params, states, problem(x0, d, o))

    def linearise(x0, d, o):
        return solver.linearise(config, params, U, problem(x0, d, o), scales, lam)

    def qp(lin):
        return solver.qp_step(config, U, lin, scales, 0.0, scales.penalty)

    def init(x0, d, o):
        return solver.sqp_iteration(config, params, problem(x0, d, o), scales,
                               solver.initial_context(scales, U, lam))

    def iterate(x0, d, o, ctx):
        return solver.sqp_iteration(config, params, problem(x0, d, o), scales, ctx)

    B = x0.shape[0]
    lin = jax.vmap(linearise)(x0, desired, obstacles)
    ctx = jax.vmap(init)(x0, desired, obstacles)
    pieces = {"pair derivatives": (hessian, (x0, desired, obstacles)),
              "linearise": (linearise, (x0, desired, obstacles)), "QP": (qp, (lin,)),
              "init": (init, (x0, desired, obstacles)),
              "iterate": (iterate, (x0, desired, obstacles, ctx))}
    for name, (f, args) in pieces.items():
        _, t, _ = timed(compiler.jit(jax.vmap(f)), *args, repeats=5, number=5 if B == 1 else 1)
        print(f"  B={B:5d} {name:18s} {t / B * 1e3:8.4f} ms per problem")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,1024")
    ap.add_argument("--split", action="store_true", help="time each piece of an iteration")
    args = ap.parse_args(argv)
    print(machine())
    params = ArmParams.paper().astype(jnp.float32)
    config = nmpc.NMPCConfig.paper().astype(jnp.float32)
    solve = compiler.jit(jax.vmap(solver.solve, in_axes=(None, None, 0, 0, 0)))
    for B in map(int, args.batches.split(",")):
        x0, desired, obstacles = problems(params, B)
        t0 = time.perf_counter()
        solve.lower(config, params, x0, desired, obstacles).compile()
        compile_s = time.perf_counter() - t0
        _, t, _ = timed(solve, config, params, x0, desired, obstacles, repeats=3,
                                number=5 if B == 1 else 1)
        print(f"solve B={B:5d} float32: compile {compile_s:.1f} s, {t * 1e3:9.2f} ms per call, "
              f"{t / B * 1e3:8.3f} ms per solve")
        if args.split:
            split(config, params, x0, desired, obstacles)


if __name__ == "__main__":
    main()
