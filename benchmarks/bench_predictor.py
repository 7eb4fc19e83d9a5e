"""Speed of one predictor update (all its Levenberg-Marquardt iterations), alone and vmapped.

Run: python benchmarks/bench_predictor.py [--windows 25,50,100,200,400] [--iterations 1,2,4]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _timing import compile_and_time, machine

from jaxnmpc import predictor as pr


def warm_state(cfg, n_objects: int):
    """States whose windows are full, as after a long run."""
    t = np.arange(cfg.window + 4)[:, None] * 0.5
    path = np.stack([0.5 * np.cos(0.03 * t), 0.5 * np.sin(0.03 * t), 0.1 * np.sin(0.1 * t)], -1)
    path = jnp.asarray(path[:, 0, :], jnp.float32)

    def fill(key):
        s = pr.init(cfg, key, jnp.float32)
        return jax.lax.fori_loop(0, path.shape[0], lambda k, s: pr.update(s, path[k]), s)

    keys = jax.random.split(jax.random.PRNGKey(0), n_objects)
    return jax.jit(jax.vmap(fill))(keys), path[-1] + 0.001


def measure(window: int, iterations: int, batches=(1, 256)):
    cfg = pr.PredictorConfig(window=window, iterations=iterations)
    rows = []
    for B in batches:
        states, meas = warm_state(cfg, B)
        meas = jnp.broadcast_to(meas, (B, 3))
        f = jax.jit(jax.vmap(pr.update))
        c, t = compile_and_time(f, states, meas, number=20 if B == 1 else 3)
        rows.append((B, c, t))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", default="100")
    ap.add_argument("--iterations", default="1,2")
    args = ap.parse_args(argv)
    print(machine())
    print(f"{'N':>4} {'iters':>5} {'B':>5} {'compile s':>9} {'ms/update (B=1)':>16} "
          f"{'object-updates/s':>17}")
    for n in map(int, args.windows.split(",")):
        for it in map(int, args.iterations.split(",")):
            for B, c, t in measure(n, it):
                print(f"{n:4d} {it:5d} {B:5d} {c:9.2f} {t * 1e3 / (1 if B == 1 else B):16.3f} "
                      f"{B / t:17.0f}")


if __name__ == "__main__":
    main()
