"""The real-time iteration (RTI) against the full solve on both paper scenes, and the weight
sweep on one device against four forced host devices (paper settings, float32).

1. Each paper scene (rectangle 90 s, moving target 60 s) with `NMPCConfig.paper()` (up to 12
   SQP iterations per sample, converged ones stop early) and with `iterations = 1` (RTI: one
   linearisation per sample, warm-started from the previous sample's plan): compile time apart,
   wall time per closed-loop step, RMS tracking after 10 s, minimum true clearance, capture
   time, fallbacks, SQP iterations used.
2. A 3-point Q sweep of the rectangle (`sweep.sweep`) on one device and, in a subprocess, on 4
   forced host devices: the largest tip difference between the two (target <= 0.01 mm).

Run: python benchmarks/bench_rti.py [--rectangle 90] [--target 60] [--sweep-duration 30]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine

from jaxnmpc import closed_loop, compiler, metrics, scenarios, sweep
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams

SWEEP_Q = (0.5, 1.0, 2.0)
TIP_TARGET_M = 1e-5


def f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if getattr(x, "dtype", None) == jnp.float64 else x, tree)


def closed_loop_row(scene, config, params, key) -> dict:
    t0 = time.perf_counter()
    run = compiler.jit(closed_loop.simulate).lower(scene, config, params, key).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(run(scene, config, params, key))
    t0 = time.perf_counter()
    trace = jax.block_until_ready(run(scene, config, params, key))
    run_s = time.perf_counter() - t0
    trace = jax.tree.map(np.asarray, trace)
    m = metrics.summary(trace, config, scene.mode, T=scene.T)
    return {"compile_s": compile_s, "ms_per_step": 1e3 * run_s / scene.steps,
            "rms_mm": 1e3 * m["rms_tracking_error_m"], "min_clearance_mm":
            1e3 * m["min_clearance_m"], "capture_s": m.get("capture_time_s"),
            "fallbacks": int(trace.fallback.sum()), "mean_iterations":
            float(trace.iterations.mean())}


def rti(durations: dict) -> None:
    params, key = f32(ArmParams.paper()), jax.random.PRNGKey(0)
    solvers = {"full (<= 12 its)": f32(NMPCConfig.paper()),
               "RTI (1 it)": f32(NMPCConfig.paper(iterations=1))}
    print(f"{'scene':14s} {'solve':17s} {'compile s':>9s} {'ms/step':>8s} {'RMS mm':>7s} "
          f"{'min clr mm':>10s} {'capture s':>9s} {'fallbk':>6s} {'its':>5s}")
    for name, duration in durations.items():
        scene = f32(getattr(scenarios, name)(duration=duration))
        for label, config in solvers.items():
            r = closed_loop_row(scene, config, params, key)
            capture = "-" if r["capture_s"] is None else f"{r['capture_s']:.1f}"
            print(f"{name:14s} {label:17s} {r['compile_s']:9.1f} {r['ms_per_step']:8.2f} "
                  f"{r['rms_mm']:7.2f} {r['min_clearance_mm']:10.2f} {capture:>9s} "
                  f"{r['fallbacks']:6d} {r['mean_iterations']:5.2f}", flush=True)


def sweep_tips(duration: float, chunk: int | None = None) -> np.ndarray:
    scene = f32(scenarios.rectangle(duration=duration))
    grid = sweep.grid(Q=list(SWEEP_Q), R=[0.05])
    trace, _ = sweep.sweep(scene, f32(NMPCConfig.paper()), grid, chunk=chunk)
    return np.asarray(trace.tip)


def devices(duration: float) -> None:
    t0 = time.perf_counter()
    one, alone = sweep_tips(duration), sweep_tips(duration, chunk=1)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    code = ("import sys, json, jax; sys.path.insert(0, sys.argv[1]); import bench_rti; "
            "assert len(jax.devices()) == 4; "
            "print('RESULT' + json.dumps(bench_rti.sweep_tips(float(sys.argv[2])).tolist()))")
    out = subprocess.run([sys.executable, "-c", code, os.path.dirname(__file__), str(duration)],
                         env=env, capture_output=True, text=True, check=True).stdout
    four = np.array(json.loads(next(x for x in out.splitlines()
                                    if x.startswith("RESULT"))[len("RESULT"):]))
    print(f"\nQ sweep {SWEEP_Q} of the rectangle, {duration:g} s: max tip difference against 4 "
          f"devices (target <= {1e3 * TIP_TARGET_M:g} mm):")
    for label, tips in (("1 device, the 3 runs vmapped", one),
                        ("1 device, one run per call (chunk = 1)", alone)):
        diff = float(np.max(np.linalg.norm(tips - four, axis=-1)))
        print(f"  {label:40s} {1e3 * diff:.2e} mm "
              f"({'met' if diff <= TIP_TARGET_M else 'missed'})")
    print(f"  {time.perf_counter() - t0:.0f} s")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sweep-only", action="store_true")
    ap.add_argument("--rectangle", type=float, default=90.0)
    ap.add_argument("--target", type=float, default=60.0)
    ap.add_argument("--sweep-duration", type=float, default=30.0)
    args = ap.parse_args(argv)
    print(machine())
    if not args.sweep_only:
        rti({"rectangle": args.rectangle, "moving_target": args.target})
    devices(args.sweep_duration)


if __name__ == "__main__":
    main()
