"""Sections 3-6: how jaxnmpc's own cost grows with the batch of closed loops, the predictor's
window, the horizons, and forced host devices."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp

from jaxnmpc import compiler, predictor, scenarios, solver
from jaxnmpc.bench.problems import f32
from jaxnmpc.bench.timing import executable, timed
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import SAMPLING_PERIOD, ArmParams

__all__ = ["closed_loop_throughput", "growth", "predictor_scaling", "scale_out"]


def closed_loop_throughput(batches: dict, steps=10, log=print) -> list[dict]:
    """Scenario-steps per second of `simulate` on random scenes against batch size,
    {dtype name: batch sizes}."""
    from jaxnmpc import sweep

    rows = []
    for dtype, sizes in batches.items():
        with jax.enable_x64(dtype == "float64"):
            for B in sizes:
                scenes, _, _ = scenarios.random_scenes(0, B, duration=steps * 0.5)
                config = NMPCConfig.paper()
                _, timing = sweep.monte_carlo(scenes, config)
                _, again = sweep.monte_carlo(scenes, config)  # compiled: the run alone
                rows.append({"dtype": dtype, "batch": B, "compile_s": timing.compile_s,
                             "run_s": again.run_s,
                             "scenario_steps_per_s": B * steps / again.run_s})
                log(f"[bench] simulate {dtype} B={B}: compile {timing.compile_s:.1f} s, "
                    f"{rows[-1]['scenario_steps_per_s']:.0f} scenario-steps/s")
    return rows


def scale_out(device_counts, batch=16, steps=10, log=print) -> list[dict]:
    """Monte-Carlo throughput on 1, 2, 4 ... forced host devices (one subprocess each, running
    `jaxnmpc.bench.scaleout_worker`: the device count is fixed when JAX starts)."""
    rows = []
    for d in device_counts:
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={d}",
               "JAX_PLATFORMS": "cpu"}
        proc = subprocess.run([sys.executable, "-m", "jaxnmpc.bench.scaleout_worker",
                               str(batch), str(steps * 0.5)],
                              env=env, capture_output=True, text=True, check=True)
        line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
        r = json.loads(line[len("RESULT"):])
        rows.append({**r, "batch": batch, "scenario_steps_per_s": batch * steps / r["run_s"]})
        log(f"[bench] Monte-Carlo on {d} forced host device(s): "
            f"{rows[-1]['scenario_steps_per_s']:.0f} scenario-steps/s")
    return rows


def predictor_scaling(windows, iterations, log=print) -> list[dict]:
    """One predictor update against the window N and LM iterations per sample, the window full."""
    t = scenarios.sample_times(420, SAMPLING_PERIOD)
    path = jax.vmap(scenarios.paper_obstacle)(t).astype(jnp.float32)
    update = compiler.jit(predictor.update)
    rows = []
    for N in windows:
        for it in iterations:
            cfg = predictor.PredictorConfig(window=N, iterations=it)
            s = predictor.init(cfg, jax.random.PRNGKey(0), jnp.float32)
            compile_s, exe = executable(update, s, path[0])
            for k in range(N + 1):  # fill the window
                s = exe(s, path[k])
            _, run_s, _ = timed(exe, s, path[N + 1], repeats=20)
            rows.append({"window": N, "iterations": it, "compile_s": compile_s,
                         "median_ms": 1e3 * run_s})
            log(f"[bench] predictor N={N} iterations={it}: {rows[-1]['median_ms']:.3f} ms")
    return rows


def growth(pairs, log=print) -> list[dict]:
    """B = 1 solve time against N_p and N_c at the rectangle's start."""
    params = f32(ArmParams.paper())
    solve = compiler.jit(solver.solve)
    rows = []
    for Np, Nc in pairs:
        config = f32(NMPCConfig.paper(Np=Np, Nc=Nc))
        compile_s, run_s, _ = timed(solve, config, params, *_rectangle_start(Np), repeats=10)
        rows.append({"Np": Np, "Nc": Nc, "compile_s": compile_s, "median_ms": 1e3 * run_s})
        log(f"[bench] growth Np={Np} Nc={Nc}: compile {compile_s:.1f} s, "
            f"{rows[-1]['median_ms']:.2f} ms per solve")
    return rows


def _rectangle_start(Np: int):
    """The rectangle's start: its first state, the path ahead, the sphere of eq. (9) ahead."""
    scene = f32(scenarios.rectangle(duration=(Np + 1) * SAMPLING_PERIOD))
    x0 = jnp.concatenate([scene.q0, scene.qd0])
    obstacles = scene.obstacles.over_horizon(scene.obstacles.spheres.center[1:Np + 1])
    return x0, scene.desired[1:Np + 1], obstacles
