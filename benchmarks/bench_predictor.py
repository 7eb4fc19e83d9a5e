"""Speed of one predictor update (one recursive least-squares update, or all the sliding window's
Levenberg-Marquardt iterations), alone and vmapped.

Two ways of calling it: one jitted call per update (what this benchmark always measured), and 50
updates inside one `lax.scan`, as the closed loop runs them (at B = 1 most of a lone call is
dispatching the state's 25 leaves). Wall time and process CPU time are both printed: on a shared
machine the CPU time is the steadier of the two.

Run: python benchmarks/bench_predictor.py [--methods rls,window] [--windows 25,50,100,200,400]
         [--iterations 1,2,4]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed

from jaxnmpc import compiler, predictor

SCAN = 50  # updates per call in the scanned variant


def warm_state(cfg, n_objects: int):
    """States whose windows are full, as after a long run."""
    fill_to = cfg.window + 4  # as many samples for "rls", whose covariance then has settled
    t = np.arange(fill_to + SCAN)[:, None] * 0.5
    path = np.stack([0.5 * np.cos(0.03 * t), 0.5 * np.sin(0.03 * t), 0.1 * np.sin(0.1 * t)], -1)
    path = jnp.asarray(path[:, 0, :], jnp.float32)

    def fill(key):
        s = predictor.init(cfg, key, jnp.float32)
        return jax.lax.fori_loop(0, fill_to, lambda k, s: predictor.update(s, path[k]), s)

    keys = jax.random.split(jax.random.PRNGKey(0), n_objects)
    return compiler.jit(jax.vmap(fill))(keys), path[fill_to:]


def _scanned(states, meas):
    """SCAN updates of every object in one call: meas (SCAN, B, 3)."""
    step = jax.vmap(predictor.update)
    return jax.lax.scan(lambda s, m: (step(s, m), None), states, meas)[0]


def cpu_time(fn, *args, repeats: int = 5, number: int = 10):
    """Median process CPU seconds per call (all threads), after a warm-up call."""
    jax.block_until_ready(fn(*args))
    return timed(fn, *args, repeats=repeats, number=number, clock=time.process_time)[1]


def measure(cfg: predictor.PredictorConfig, batches=(1, 256)):
    """Rows (B, how, compile s, wall s per update of one object, CPU s per object-update)."""
    rows = []
    for B in batches:
        states, path = warm_state(cfg, B)
        meas = jnp.broadcast_to(path[0] + 0.001, (B, 3))
        f = compiler.jit(jax.vmap(predictor.update))
        number = 20 if B == 1 else 3
        c, t, _ = timed(f, states, meas, number=number, repeats=5)
        rows.append((B, "call", c, t / B, cpu_time(f, states, meas, number=number) / B))
        g = compiler.jit(_scanned)
        seq = jnp.broadcast_to(path[:SCAN, None, :], (SCAN, B, 3))
        c, t, _ = timed(g, states, seq, repeats=3, number=2 if B == 1 else 1)
        per = SCAN * B
        rows.append((B, "scan", c, t / per, cpu_time(g, states, seq, repeats=3, number=1) / per))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", default="100")
    ap.add_argument("--iterations", default="1,2")
    ap.add_argument("--methods", default="rls,window")
    args = ap.parse_args(argv)
    print(machine())
    print(f"{'method':>6} {'N':>4} {'iters':>5} {'B':>5} {'how':>5} {'compile s':>9} "
          f"{'ms/update':>10} {'CPU ms/update':>13} {'object-updates/s':>17}")
    configs = []
    for method in args.methods.split(","):
        if method == "rls":  # no window, no iterations: one recursive update per sample
            configs.append(predictor.PredictorConfig(method="rls"))
            continue
        configs += [predictor.PredictorConfig(window=n, iterations=it)
                    for n in map(int, args.windows.split(","))
                    for it in map(int, args.iterations.split(","))]
    for cfg in configs:
        n, it = ("-", "-") if cfg.method == "rls" else (cfg.window, cfg.iterations)
        for B, how, c, t, cpu in measure(cfg):
            print(f"{cfg.method:>6} {n:>4} {it:>5} {B:5d} {how:>5} {c:9.2f} {t * 1e3:10.3f} "
                  f"{cpu * 1e3:13.3f} {1 / t:17.0f}", flush=True)


if __name__ == "__main__":
    main()
