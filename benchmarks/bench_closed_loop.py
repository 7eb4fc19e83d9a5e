"""The cost of the shared closed loop: the rectangle run by `closed_loop.simulate` (its own
program, the mode static) against it on the scene padded by `closed_loop.pad` (the program
that `jaxnmpc paper` shares between its two scenes: the mode a traced flag, each step under a
branch), and
the moving target padded to the rectangle's length against its own program. Paper settings,
float32; the runs called in turn, so that a shared machine's load falls on all alike.
Target: the rectangle's time per step within a few per cent of its own program's.

Run: python benchmarks/bench_closed_loop.py [--repeats 3]   (compiles four closed loops, or
loads them from the persistent cache: jaxnmpc.enable_compilation_cache)
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
from _timing import machine

from jaxnmpc import cache, closed_loop, compiler, scenarios
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams


def f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if getattr(x, "dtype", None) == jnp.float64 else x, tree)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cache.enable_compilation_cache()
    config, params, key = f32(NMPCConfig.paper()), f32(ArmParams.paper()), jax.random.PRNGKey(0)
    rect, target = f32(scenarios.rectangle()), f32(scenarios.moving_target())
    # the measurement as `jaxnmpc paper` passes it, so that its cached programs serve here
    meas = {"measurement": closed_loop.MeasurementNoise(noise=jnp.float32(0.0))}
    length = max(rect.steps, target.steps)
    pad = closed_loop.pad
    runs = {"rectangle, own program": (rect, rect.steps),
            "rectangle, shared program": (pad(rect, length), rect.steps),
            "moving target, own program": (target, target.steps),
            "moving target, shared program": (pad(target, length), target.steps)}
    compiled = {}
    print(machine())
    run = compiler.jit(closed_loop.simulate)
    for name, (scene, _) in runs.items():
        t0 = time.perf_counter()
        with cache.watch() as w:
            compiled[name] = run.lower(scene, config, params, key, **meas).compile()
        print(f"{name}: {w.describe(time.perf_counter() - t0)} (tracing included)", flush=True)
    wall, cpu = ({name: [] for name in runs} for _ in range(2))
    for _ in range(args.repeats):
        for name, (scene, _) in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled[name](scene, config, params, key, **meas))
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    # CPU time (all threads of this process) is what a loaded machine distorts least
    print(f"\nms per closed-loop step, the runs in turn, {args.repeats} each: wall median, "
          "wall min, CPU median")
    for name, (_, steps) in runs.items():
        print(f"  {name:30s} {1e3 * statistics.median(wall[name]) / steps:7.2f}  "
              f"{1e3 * min(wall[name]) / steps:7.2f}  "
              f"{1e3 * statistics.median(cpu[name]) / steps:7.2f}   ({steps} steps)")


if __name__ == "__main__":
    main()
