"""Why a 5e-8 m plant difference changes the rectangle's RMS: where the built-in and MuJoCo runs
part, what the solves were doing there, and how the loop responds to plant perturbations of
growing size, with today's solve budget and with solves run to convergence.

    python experiments/roundoff.py [--skip-converged]       # float32: JSON on stdout
    python experiments/roundoff.py --x64 --skip-converged   # the same in float64
    python experiments/roundoff.py --figure                  # docs/figures/roundoff.png

Prints the figures of docs/controller.md ("The loop and round-off"); the tip paths go to
--data, from which --figure draws both precisions over each other.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from jaxnmpc import closed_loop, compiler, metrics, mujoco_plant, scenarios, solver, sweep
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams

TRANSIENT = 10.0  # [s] as `jaxnmpc simulate` reports the RMS
EPSILONS = (0.0, 1e-7, -1e-7, 1e-6, -1e-6, 1e-5, -1e-5, 1e-4, -1e-4, 1e-3, -1e-3)
PART = 1e-3  # [m] tip difference at which two runs count as parted


def rms_mm(trace, config, T) -> float:
    return 1e3 * metrics.summary(trace, config, "path", transient=TRANSIENT,
                                 T=T)["rms_tracking_error_m"]


def parting(a, b) -> int | None:
    """The first sample at which the tips differ by more than PART, or None."""
    d = np.linalg.norm(np.asarray(a.tip) - np.asarray(b.tip), axis=-1)
    idx = np.flatnonzero(d > PART)
    return int(idx[0]) if idx.size else None


def solve_rows(trace, k0: int, k1: int) -> list[dict]:
    return [dict(k=k, t=float(trace.t[k]), iterations=int(trace.iterations[k]),
                 status=solver.STATUS[int(trace.status[k])],
                 violation=float(trace.violation[k]), clearance_mm=1e3 * float(trace.clearance[k]),
                 cost=float(trace.cost[k]))
            for k in range(k0, k1)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--data", type=Path, default=Path("/tmp/roundoff"))
    ap.add_argument("--figure", action="store_true", help="draw from --data, run nothing")
    ap.add_argument("--skip-converged", action="store_true")
    ap.add_argument("--x64", action="store_true", help="run everything in float64")
    ap.add_argument("--eps", type=lambda v: tuple(float(x) for x in v.split(",")),
                    default=EPSILONS, help="relative plant mass perturbations")
    args = ap.parse_args()
    if args.figure:
        return figure(args.data, args.out, args.duration)
    jax.config.update("jax_enable_x64", args.x64)
    args.data.mkdir(parents=True, exist_ok=True)
    precision = "float64" if args.x64 else "float32"
    scene = scenarios.rectangle(duration=args.duration)
    T = scene.T
    params = ArmParams.paper()
    key = jax.random.PRNGKey(0)
    report = {}
    configs = {"default": NMPCConfig.paper()}
    if not args.skip_converged:
        configs["converged"] = NMPCConfig.paper(iterations=100, qp_iterations=20)
    for name, config in configs.items():
        builtin = compiler.jit(closed_loop.simulate)(scene, config, params, key)
        builtin = jax.tree.map(np.asarray, builtin)
        mj = mujoco_plant.simulate(scene, config, params, key)
        k = parting(builtin, mj)
        entry = {"builtin_rms_mm": rms_mm(builtin, config, T),
                 "mujoco_rms_mm": rms_mm(mj, config, T),
                 "parting_sample": k, "max_tip_difference_mm":
                 1e3 * float(np.max(np.linalg.norm(builtin.tip - mj.tip, axis=-1))),
                 "converged_fraction": float(np.mean(builtin.converged))}
        if k is not None:
            entry["builtin_solves"] = solve_rows(builtin, max(k - 4, 0), min(k + 3, scene.steps))
            entry["mujoco_solves"] = solve_rows(mj, max(k - 4, 0), min(k + 3, scene.steps))
            entry["first_difference"] = {
                "tip_m": [float(np.linalg.norm(builtin.tip[j] - mj.tip[j]))
                          for j in range(max(k - 4, 0), min(k + 3, scene.steps))]}
        points = {"mass_scale": 1.0 + np.asarray(args.eps)}
        traces, timing = sweep.sweep(scene, config, points, params=params, key=key)
        rows = []
        for i, eps in enumerate(args.eps):
            tr = jax.tree.map(lambda x, i=i: x[i], traces)
            rows.append(dict(eps=eps, rms_mm=rms_mm(tr, config, T),
                             parting_sample=parting(tr, builtin),
                             min_clearance_mm=1e3 * float(np.min(tr.clearance)),
                             converged=float(np.mean(tr.converged))))
        entry["perturbed"] = rows
        entry["sweep_run_s"] = timing.run_s
        report[name] = entry
        print(json.dumps({name: entry}, indent=1, default=str), flush=True)
        np.savez(args.data / f"{name}_{precision}.npz", builtin=builtin.tip, mujoco=mj.tip,
                 perturbed=np.asarray(traces.tip), eps=np.asarray(args.eps))
    (args.data / f"{precision}.json").write_text(json.dumps(report, indent=1, default=str))


def _error_mm(tip, desired):
    return 1e3 * np.linalg.norm(tip - desired, axis=-1)


def figure(data: Path, out: Path, duration: float) -> None:
    """The rectangle's tracking error over time: every perturbed run and MuJoCo's, float32 on
    the left, float64 on the right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    desired = np.asarray(scenarios.rectangle(duration=duration).desired)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, precision in zip(axes, ("float32", "float64"), strict=True):
        run = np.load(data / f"default_{precision}.npz")
        K = run["builtin"].shape[0]
        t = np.arange(K) * 0.5
        for i, tip in enumerate(run["perturbed"]):
            ax.plot(t, _error_mm(tip, desired[:K]), color="tab:blue", linewidth=0.8, alpha=0.6,
                    label="built-in, masses x (1 + eps)" if i == 0 else None)
        ax.plot(t, _error_mm(run["mujoco"], desired[:K]), "--", color="tab:red", linewidth=1.2,
                label="MuJoCo")
        eps = np.abs(run["eps"][run["eps"] != 0])
        ax.set_title(f"{precision}: {len(run['eps'])} runs, |eps| in "
                     f"[{eps.min():.0e}, {eps.max():.0e}] and 0")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("tracking error |tip - desired| [mm]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "roundoff.png", dpi=110)
    plt.close(fig)

if __name__ == "__main__":
    main()
