"""Speed of one NMPC solve at paper settings (float32): B = 1 latency, amortised batched time,
and compile time. Run: python benchmarks/bench_nmpc.py [--batches 1,1024]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed

from jaxnmpc import geometry, nmpc, solver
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
    obstacles = jax.vmap(lambda c: base.replace(spheres=base.spheres.replace(center=c)))(centres)
    return x0, desired, obstacles


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,1024")
    args = ap.parse_args(argv)
    print(machine())
    params = ArmParams.paper().astype(jnp.float32)
    config = nmpc.NMPCConfig.paper().astype(jnp.float32)
    solve = jax.jit(jax.vmap(solver.solve, in_axes=(None, None, 0, 0, 0)))
    for B in map(int, args.batches.split(",")):
        x0, desired, obstacles = problems(params, B)
        t0 = time.perf_counter()
        solve.lower(config, params, x0, desired, obstacles).compile()
        compile_s = time.perf_counter() - t0
        _, t, _ = timed(solve, config, params, x0, desired, obstacles, repeats=3,
                                number=5 if B == 1 else 1)
        print(f"solve B={B:5d} float32: compile {compile_s:.1f} s, {t * 1e3:9.2f} ms per call, "
              f"{t / B * 1e3:8.3f} ms per solve")


if __name__ == "__main__":
    main()
