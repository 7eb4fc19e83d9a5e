"""Cost of one `controller.step` against its parts, and the closed loop with MuJoCo as the plant
against the built-in plant (paper settings, float32).

1. `controller.step` at B = 1 (jitted, warm: predictors trained on 40 samples of the rectangle
   scene, the solve warm-started) against `solver.solve` alone plus the predictor updates alone on
   the same inputs, the three called in turn (a shared machine's load then falls on all alike),
   median and min of many rounds. Target: step <= solve + updates + 0.2 ms.
2. The rectangle run with MuJoCo integrating the arm (Python loop: jitted sample, mj_step) against
   the built-in plant's (`closed_loop.simulate`, one compiled scan): wall time after compilation
   (target <= 2x), RMS tracking error after 10 s (target within 10 %), steps in collision.

Run: python benchmarks/bench_controller.py [--duration 90] [--calls 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine

from jaxnmpc import (
    closed_loop,
    compiler,
    controller,
    dynamics,
    metrics,
    predictor,
    scenarios,
    solver,
)
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams


def f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if getattr(x, "dtype", None) == jnp.float64 else x, tree)


def interleaved(fns: dict, calls: int) -> dict:
    """{name: (median, min) seconds of one call}, the functions called in turn, each blocked
    on, so that the load of a shared machine falls on all of them alike."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = {name: [] for name in fns}
    for _ in range(calls):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(t), min(t)) for name, t in times.items()}


def step_against_parts(calls: int, warm_samples: int = 40):
    params, config = f32(ArmParams.paper()), f32(NMPCConfig.paper())
    scene = f32(scenarios.rectangle(duration=0.5 * (warm_samples + 1)))
    world = controller.World.from_scenario(scene)
    Np = config.Np
    ctl = controller.init(config, params, spheres=1, key=jax.random.PRNGKey(0),
                          boxes=scene.obstacles.box_count, dtype=jnp.float32)
    x = jnp.concatenate([scene.q0, scene.qd0])
    t0 = time.perf_counter()
    step = compiler.jit(controller.step)
    plant = compiler.jit(lambda x, V: dynamics.discrete_step(params, x, V, scene.T, 4))
    for k in range(warm_samples):  # the built-in plant, by hand, to reach a trained state
        z = controller.Measurements(spheres=scene.obstacles.spheres.center[k])
        ctl, V, _ = step(ctl, x, z, world, scene.desired[k + 1: k + 1 + Np])
        x = plant(x, V)
    print(f"[controller.step] compile + {warm_samples} warm-up samples: "
          f"{time.perf_counter() - t0:.1f} s")
    k = warm_samples
    z = controller.Measurements(spheres=scene.obstacles.spheres.center[k])
    desired = scene.desired[k + 1: k + 1 + Np]
    # the parts on the same inputs: the updates, then the solve on what they predict
    updates = compiler.jit(jax.vmap(predictor.update))
    perceived = controller.perceive(ctl, z, tracked=False)
    _, target_path, obstacles = controller.horizon_obstacles(perceived, x, world, desired)
    t0 = time.perf_counter()
    solve = compiler.jit(solver.solve)
    jax.block_until_ready(solve(config, params, x, target_path, obstacles, ctl.solve))
    print(f"[solver.solve] compile {time.perf_counter() - t0:.1f} s")
    t = interleaved({"step": lambda: step(ctl, x, z, world, desired),
                     "solve": lambda: solve(config, params, x, target_path, obstacles, ctl.solve),
                     "update": lambda: updates(ctl.spheres, z.spheres)}, calls)
    print(f"B = 1, {calls} rounds of the three called in turn: median (min) ms")
    for name, label in (("step", "controller.step"), ("solve", "solver.solve alone"),
                        ("update", "sphere predictor update alone")):
        print(f"  {label:32s} {1e3 * t[name][0]:8.3f} ({1e3 * t[name][1]:.3f})")
    for i, stat in enumerate(("median", "min")):
        overhead = t["step"][i] - t["solve"][i] - t["update"][i]
        print(f"  {stat}: step - (solve + update) = {1e3 * overhead:+.3f} ms (target <= +0.2 ms: "
              f"{'met' if overhead <= 2e-4 else 'missed'})")


def plants(duration: float):
    from jaxnmpc import mujoco_plant

    params, config = f32(ArmParams.paper()), f32(NMPCConfig.paper())
    scene = f32(scenarios.rectangle(duration=duration))
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    sim = compiler.jit(closed_loop.simulate).lower(scene, config, params, key).compile()
    c_builtin = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = jax.tree.map(np.asarray, jax.block_until_ready(sim(scene, config, params, key)))
    w_builtin = time.perf_counter() - t0
    tr, c_mj, w_mj = mujoco_plant.timed(scene, config, params, key)
    m_ref = metrics.summary(ref, config, "path")
    m_mj = metrics.summary(tr, config, "path")
    diff = np.linalg.norm(tr.tip - ref.tip, axis=1)
    print(f"\nrectangle, {duration:.0f} s ({scene.steps} samples), paper settings, float32")
    print(f"{'':34s} {'built-in':>10s} {'MuJoCo':>10s}")
    print(f"{'compile [s]':34s} {c_builtin:10.1f} {c_mj:10.1f}")
    print(f"{'run after compile [s]':34s} {w_builtin:10.2f} {w_mj:10.2f}   ratio "
          f"{w_mj / w_builtin:.2f} (target <= 2: {'met' if w_mj <= 2 * w_builtin else 'missed'})")
    r_ref, r_mj = m_ref["rms_tracking_error_m"], m_mj["rms_tracking_error_m"]
    print(f"{'RMS tracking after 10 s [mm]':34s} {1e3 * r_ref:10.2f} {1e3 * r_mj:10.2f}   "
          f"{100 * (r_mj / r_ref - 1):+.1f} % (target within 10 %: "
          f"{'met' if abs(r_mj / r_ref - 1) <= 0.1 else 'missed'})")
    print(f"{'min true clearance [mm]':34s} {1e3 * m_ref['min_clearance_m']:10.2f} "
          f"{1e3 * m_mj['min_clearance_m']:10.2f}")
    print(f"{'steps in collision':34s} {m_ref['collision_steps']:10d} "
          f"{m_mj['collision_steps']:10d}")
    print(f"{'tip difference, max / RMS [mm]':34s} {1e3 * diff.max():.2f} / "
          f"{1e3 * np.sqrt(np.mean(diff ** 2)):.2f}")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=90.0)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--skip-plants", action="store_true")
    args = ap.parse_args(argv)
    print(machine())
    step_against_parts(args.calls)
    if not args.skip_plants:
        plants(args.duration)


if __name__ == "__main__":
    main()
