"""Speed of the arm clearance D_o: 3 capsules x 4 obstacles, vmapped, and its gradient.

Run: python benchmarks/bench_geometry.py
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed

from jaxnmpc import compiler, geometry
from jaxnmpc.params import ArmParams


def scene(n_boxes: int):
    spheres = [geometry.Sphere(np.array([0.5, 0.1 * i, 0.2]), 0.1) for i in range(4 - n_boxes)]
    boxes = [geometry.Box(np.array([0.4, -0.5 + 0.2 * i, 0.0]), np.full(3, 0.1))
             for i in range(n_boxes)]
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype != bool else x,
                        geometry.Obstacles.create(spheres, boxes))


def main():
    print(machine())
    p = ArmParams.paper().astype(jnp.float32)
    B = 4096
    qs = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (B, 4)), jnp.float32)
    for n_boxes in (0, 1, 4):
        obs = scene(n_boxes)
        f = compiler.jit(jax.vmap(lambda q, obs=obs: geometry.clearance(p, q, obs)))
        g = compiler.jit(jax.vmap(jax.grad(
            lambda q, obs=obs: geometry.soft_clearance(p, q, obs, 0.005))))
        cf, tf, _ = timed(f, qs, repeats=5, number=10)
        cg, tg, _ = timed(g, qs, repeats=5, number=10)
        print(f"3 capsules x ({4 - n_boxes} spheres + {n_boxes} boxes), B={B}, float32: "
              f"clearance {tf / B * 1e6:.3f} us/eval (compile {cf:.2f} s), "
              f"gradient {tg / B * 1e6:.3f} us/eval (compile {cg:.2f} s)")


if __name__ == "__main__":
    main()
