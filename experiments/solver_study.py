"""The solver's certification on the Monte-Carlo scenes, one line per setting (docs/nmpc.md,
"Certified solves"): the share of certified solves, the statuses and tests, iterations,
collisions, unsafe plans and throughput.

    python experiments/solver_study.py [float32|float64] [SCENES] [ITERATIONS] [SEED] \\
        ['[{"merit_penalty": 2.0}, ...]']

Each JSON object is a set of traced `NMPCConfig` overrides: all share one compiled program.
"""

import json
import sys

import jax
import numpy as np


def main(precision="float64", scenes=64, iterations=12, seed=0, variants="[{}]"):
    jax.config.update("jax_enable_x64", precision == "float64")
    from jaxnmpc import metrics, scenarios, solver, sweep
    from jaxnmpc.nmpc import NMPCConfig

    batch, _, _ = scenarios.random_scenes(int(seed), int(scenes), 30.0)
    for overrides in json.loads(variants):
        config = NMPCConfig.paper(iterations=int(iterations), **overrides)
        trace, timing = sweep.monte_carlo(batch, config)
        status, test = np.asarray(trace.status), np.asarray(trace.test)
        clear = np.asarray(trace.clearance)
        unsafe = sum(metrics.unsafe_steps(jax.tree.map(lambda x, i=i: x[i], trace))
                     for i in range(status.shape[0]))
        t = np.asarray(trace.t)
        err = np.asarray(trace.tracking_error)
        rms = np.sqrt(np.mean(np.where(t >= 10.0, err, 0.0) ** 2, axis=1) / np.mean(t[0] >= 10.0))
        print(f"{precision} budget {iterations} {overrides}: median RMS tracking after 10 s "
              f"{1e3 * np.median(rms):.2f} mm; certified "
              f"{100 * np.mean(status == solver.CONVERGED):.2f}%",
              {name: int(np.sum(status == i)) for i, name in enumerate(solver.STATUS)},
              {name: int(np.sum(test == i)) for i, name in enumerate(solver.TESTS)},
              f"iterations {np.mean(np.asarray(trace.iterations)):.2f}, collisions "
              f"{int(np.sum(clear.min(axis=1) <= 0))}, least clearance {1e3 * clear.min():.2f} mm, "
              f"unsafe {unsafe}; compiled {timing.compile_s:.1f} s, run {timing.run_s:.1f} s = "
              f"{status.size / timing.run_s:.0f} scenario-steps/s", flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
