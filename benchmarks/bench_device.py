"""The batch on whatever backend JAX finds (a GPU after `pip install -e '.[cuda]'`), in one
short run: the batched solve per problem, Monte-Carlo scenario-steps/s, the gradient of a
closed loop, peak memory, and a float64 Monte-Carlo on the default device against the CPU's.

    python benchmarks/bench_device.py            # the sizes of docs/benchmarks.md (a few minutes)
    python benchmarks/bench_device.py --tiny     # every section at toy sizes (the test suite's)

Each section prints one line; compile time is reported apart from the run. `--json PATH` writes
the figures. On the CPU the device and the CPU are the same, so the last check compares a run
with itself: it is there so that the script runs where no accelerator is.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from _timing import machine, timed
from bench_nmpc import problems

from jaxnmpc import compiler, nmpc, scenarios, sensitivity, solver, studies, sweep
from jaxnmpc.params import ArmParams

FULL = dict(solve_batches=(1024, 8192, 65536), mc_batches=(1024, 8192), mc_seconds=10.0,
            gradient_seconds=20.0, check_scenes=16, check_seconds=10.0)
TINY = dict(solve_batches=(4,), mc_batches=(2,), mc_seconds=2.0, gradient_seconds=2.0,
            check_scenes=2, check_seconds=2.0)
TIP_TOLERANCE = 1e-6  # [m] the float64 runs on the device and on the CPU agree to this


def peak_memory_gb(device) -> tuple[str, float]:
    """(what, GB): the device's peak bytes in use where it reports them (GPUs), else this
    process's peak resident set (the CPU, whose device memory is the process's)."""
    stats = device.memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        return "device peak", stats["peak_bytes_in_use"] / 1e9
    return "process peak RSS", studies.peak_rss_gb()


def batched_solve(batches, lane_shares) -> list[dict]:
    """Per-problem time of one vmapped solve (float32, paper settings) at each batch size, with
    the packed loop at each LANE_SHARE (1: every instance in every pass, the plain vmapped
    loop's work)."""
    params = ArmParams.paper().astype(jnp.float32)
    config = nmpc.NMPCConfig.paper().astype(jnp.float32)
    rows, default = [], solver.LANE_SHARE
    try:
        for share in lane_shares:
            solver.LANE_SHARE = share  # read when the batched loop is traced
            for B in batches:
                solve = compiler.jit(jax.vmap(solver.solve, in_axes=(None, None, 0, 0, 0)))
                compile_s, run_s, _ = timed(solve, config, params, *problems(params, B),
                                            repeats=3)
                rows.append({"B": B, "lane_share": share, "compile_s": compile_s,
                             "us_per_problem": 1e6 * run_s / B})
                print(f"solve B={B:6d} lane share {share}: compile {compile_s:.1f} s, "
                      f"{rows[-1]['us_per_problem']:.2f} us per problem", flush=True)
    finally:
        solver.LANE_SHARE = default
    return rows


def monte_carlo(batches, seconds) -> list[dict]:
    """Closed-loop scenario-steps per second of `sweep.monte_carlo` on random scenes (float32),
    compile apart (`Timing`)."""
    rows = []
    for B in batches:
        scenes, _, _ = scenarios.random_scenes(0, B, seconds)
        _, timing = sweep.monte_carlo(scenes, nmpc.NMPCConfig.paper())
        rate = B * scenes.steps / timing.run_s
        rows.append({"B": B, "seconds": seconds, "compile_s": timing.compile_s,
                     "run_s": timing.run_s, "scenario_steps_per_s": rate})
        print(f"monte-carlo B={B:5d} ({seconds:g}-s scenes): compile {timing.compile_s:.1f} s, "
              f"run {timing.run_s:.2f} s, {rate:,.0f} scenario-steps/s", flush=True)
    return rows


def gradient(seconds) -> dict:
    """d tracking / d (Q, R) of one rectangle run (float32, implicit solves, forward mode):
    the first call (compile and run) and a second (the run)."""
    scene = jax.tree.map(lambda x: jnp.asarray(x)[None], scenarios.rectangle(duration=seconds))
    args = (scene, nmpc.NMPCConfig.paper(), ArmParams.paper(), jax.random.PRNGKey(0))
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        J, grads, _ = sensitivity.value_and_grad(*args, "tracking", ("Q", "R"))
        times.append(time.perf_counter() - t0)
    row = {"seconds": seconds, "first_call_s": times[0], "run_s": times[1],
           "value": float(J[0]), "dJ_dQ": float(grads["Q"][0]), "dJ_dR": float(grads["R"][0])}
    print(f"gradient of a {seconds:g}-s rectangle (Q, R): first call {times[0]:.1f} s, "
          f"then {times[1]:.2f} s; dJ/dQ {row['dJ_dQ']:.4g}", flush=True)
    return row


def device_equals_cpu(n, seconds) -> dict:
    """A float64 Monte-Carlo of n scenes on the default device and on the CPU: the largest tip
    difference [m] and both collision counts."""
    cpu = jax.devices("cpu")[:1]
    with jax.enable_x64(True):
        scenes, _, _ = scenarios.random_scenes(3, n, seconds)
        config = nmpc.NMPCConfig.paper().astype(jnp.float64)
        here, _ = sweep.monte_carlo(scenes, config)
        there, _ = sweep.monte_carlo(scenes, config, devices=cpu)
    collisions = [int(np.sum(np.any(t.clearance <= 0, axis=1))) for t in (here, there)]
    tip = float(np.max(np.abs(here.tip - there.tip)))
    row = {"scenes": n, "seconds": seconds, "max_tip_difference_m": tip,
           "collisions_device": collisions[0], "collisions_cpu": collisions[1],
           "equal": tip <= TIP_TOLERANCE and collisions[0] == collisions[1]}
    print(f"float64 monte-carlo, {n} scenes on {jax.devices()[0].platform} and on the CPU: "
          f"largest tip difference {tip:.2e} m, collisions {collisions[0]} and {collisions[1]}"
          f" ({'equal' if row['equal'] else 'NOT EQUAL'})", flush=True)
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="every section at toy sizes")
    ap.add_argument("--lane-shares", help="the packed loop's LANE_SHARE values to time (1: "
                    f"the plain vmap; default {solver.LANE_SHARE},1, with --tiny "
                    f"{solver.LANE_SHARE})")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    sizes = TINY if args.tiny else FULL
    shares = args.lane_shares or (f"{solver.LANE_SHARE}" if args.tiny else
                                  f"{solver.LANE_SHARE},1")
    device = jax.devices()[0]
    print(machine())
    print(f"backend {jax.default_backend()}: {device.device_kind} ({len(jax.devices())} "
          f"device(s))", flush=True)
    out = {"backend": jax.default_backend(), "device": device.device_kind,
           "solve": batched_solve(sizes["solve_batches"], [int(s) for s in shares.split(",")]),
           "monte_carlo": monte_carlo(sizes["mc_batches"], sizes["mc_seconds"]),
           "gradient": gradient(sizes["gradient_seconds"])}
    out["peak_memory"] = dict(zip(("what", "GB"), peak_memory_gb(device), strict=True))
    print(f"{out['peak_memory']['what']}: {out['peak_memory']['GB']:.2f} GB", flush=True)
    out["device_equals_cpu"] = device_equals_cpu(sizes["check_scenes"], sizes["check_seconds"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
