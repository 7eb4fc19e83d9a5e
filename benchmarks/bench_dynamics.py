"""Speed of the plant model: vmapped discrete_step, and the compile time of a rollout gradient.

Also prints the accuracy-vs-cost table behind the default number of RK4 substeps.
Run: python benchmarks/bench_dynamics.py
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed

from jaxnmpc import compiler, dynamics
from jaxnmpc.params import ArmParams


def main():
    print(machine())
    p = ArmParams.paper().astype(jnp.float32)
    rng = np.random.default_rng(0)
    for B in (1, 4096):
        x = jnp.asarray(rng.normal(size=(B, 8)) * 0.3, jnp.float32)
        V = jnp.asarray(rng.uniform(-24, 24, (B, 4)), jnp.float32)
        f = compiler.jit(jax.vmap(lambda x, v: dynamics.discrete_step(p, x, v, 0.5), (0, 0)))
        c, t, _ = timed(f, x, V, number=50 if B == 1 else 10, repeats=5)
        print(f"discrete_step B={B:5d} float32: compile {c:.2f} s, "
              f"{t * 1e6:9.2f} us/call, {t / B * 1e6:7.3f} us per scenario-step")

    def loss(U):
        return jnp.sum(dynamics.rollout(p, jnp.zeros(8, jnp.float32), U, 0.5) ** 2)

    t0 = time.perf_counter()
    compiler.jit(jax.value_and_grad(loss)).lower(jnp.ones((5, 4), jnp.float32)).compile()
    print(f"value_and_grad of a 5-step rollout: trace + compile {time.perf_counter() - t0:.2f} s")

    print("\nRK4 substeps per T = 0.5 s (float64 reference: 256 substeps), 20 s of random voltages")
    jax.config.update("jax_enable_x64", True)
    p64 = ArmParams.paper()
    x0 = jnp.array([0.1, 0.5, -0.6, 0.4, 0.1, -0.1, 1.0, -1.5])
    Vs = jnp.asarray(rng.uniform(-24, 24, (40, 4)))
    ref = compiler.jit(lambda x, U: dynamics.rollout(p64, x, U, 0.5, 256))(x0, Vs)
    print(f"{'substeps':>8} {'max |dq| [rad]':>15} {'tip error [m]':>14} {'us/step B=4096':>15}")
    from jaxnmpc.kinematics import forward_kinematics

    tip = jax.vmap(lambda x: forward_kinematics(p64, x[:4]))
    xs32 = jnp.zeros((4096, 8), jnp.float32)
    V32 = jnp.ones((4096, 4), jnp.float32)
    for n in (1, 2, 4, 8):
        out = compiler.jit(lambda x, U, n=n: dynamics.rollout(p64, x, U, 0.5, n))(x0, Vs)
        dq = float(jnp.max(jnp.abs(out[:, :4] - ref[:, :4])))
        dtip = float(jnp.max(jnp.linalg.norm(tip(out) - tip(ref), axis=1)))
        f = compiler.jit(jax.vmap(lambda x, v, n=n: dynamics.discrete_step(p, x, v, 0.5, n)))
        _, t, _ = timed(f, xs32, V32, repeats=5, number=10)
        print(f"{n:8d} {dq:15.2e} {dtip:14.2e} {t / 4096 * 1e6:15.3f}")


if __name__ == "__main__":
    main()
