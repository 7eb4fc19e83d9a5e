"""The prediction margins compared (docs/conformal.md): no margin, the recent maximum error and
the online conformal bound (each with the near steps' reach, `NMPCConfig.reach_steps`), each
with both predictors (with `fallback`), on random and adversarial scenes (float32,
`NMPCConfig.paper()`, seed 0); and the rectangle's tracking with and without them.
Figures printed, written to experiments/out/conformal.json and docs/figures/conformal.png.
With --variants, instead: the adversarial scenes with the predictors that do not extrapolate
an abrupt turn (constant velocity, the network with `fallback` or `bounded_change`), written to
experiments/out/conformal_variants.json.

    python experiments/conformal.py [--scenes 256] [--duration 30] [--variants]
"""

import argparse
from pathlib import Path

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from jaxnmpc import metrics, scenarios, sweep  # noqa: E402
from jaxnmpc.cache import enable_compilation_cache  # noqa: E402
from jaxnmpc.nmpc import NMPCConfig  # noqa: E402
from jaxnmpc.output import write_json  # noqa: E402
from jaxnmpc.predictor import PredictorConfig  # noqa: E402
from jaxnmpc.studies import MARGINS, margin_config  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TRANSIENT = 10.0  # [s] RMS tracking after it, as `jaxnmpc paper` reports it
# `fallback`: the setting the margin's collision figures need (docs/conformal.md, the variants)
PREDICTORS = {"window fallback": PredictorConfig(fallback=True),
              "rls fallback": PredictorConfig(method="rls", fallback=True)}
VARIANTS = {"cv": PredictorConfig(kind="cv"),
            "window fallback": PredictorConfig(fallback=True),
            "rls fallback": PredictorConfig(method="rls", fallback=True),
            "window bounded": PredictorConfig(bounded_change=True),
            "rls bounded": PredictorConfig(method="rls", bounded_change=True)}


def family_rows(motions, n, duration, log, predictors=PREDICTORS, margins=MARGINS):
    scenes, _ = scenarios.motion_scenes(motions, 0, n, duration)
    base = NMPCConfig.paper()
    truth, _ = sweep.monte_carlo(scenes, base, oracle=True)
    oracle_safe = np.min(np.asarray(truth.clearance), axis=1) > 0
    log(f"[{motions}] the oracle rung collides on {int(np.sum(~oracle_safe))} of {n} scenes")
    out = {"oracle_collisions": int(np.sum(~oracle_safe))}
    for method, predictor_config in predictors.items():
        for margin in margins:
            cfg = margin_config(base, margin)
            traces, timing = sweep.monte_carlo(scenes, cfg, predictor_config=predictor_config)
            clear = np.asarray(traces.clearance)
            misses, counts = metrics.margin_misses(traces, scenes.obstacles.sphere_mask)
            t = np.asarray(traces.t)[0]
            rms = np.sqrt(np.mean(np.asarray(traces.tracking_error)[:, t >= TRANSIENT] ** 2,
                                  axis=1))
            row = {"collisions_where_oracle_safe": int(np.sum((clear.min(1) <= 0)
                                                              & oracle_safe)),
                   "scenes_in_collision": int(np.sum(clear.min(1) <= 0)),
                   "steps_below_d_safe": float(np.mean(clear < float(cfg.d_safe))),
                   "min_clearance_m": float(clear.min()),
                   "rms_tracking_median_m": float(np.median(rms)),
                   "rms_tracking_mean_m": float(np.mean(rms)),
                   "miscoverage_by_lead": (misses / np.maximum(counts, 1)).tolist(),
                   "mean_margin_by_lead_m": np.asarray(traces.margin).mean((0, 1, 2)).tolist(),
                   "certified": float(np.mean(np.asarray(traces.converged))),
                   "scenario_steps_per_s": n * scenes.steps / timing.run_s,
                   "compile_s": timing.compile_s}
            out[f"{method}/{margin}"] = row
            log(f"[{motions}] {method:14s} {margin:9s}: {row['collisions_where_oracle_safe']} "
                f"collisions where the oracle has none, "
                f"{100 * row['steps_below_d_safe']:.3f}% of steps below d_safe, least "
                f"{1e3 * row['min_clearance_m']:.2f} mm, RMS median "
                f"{1e3 * row['rms_tracking_median_m']:.1f} mm, miscoverage "
                f"{', '.join(f'{100 * m:.1f}' for m in row['miscoverage_by_lead'])} %, "
                f"{row['scenario_steps_per_s']:.0f} steps/s")
    return out


def rectangle(log):
    scene = scenarios.rectangle(90.0)
    scenes = jax.tree.map(lambda x: x[None], scene)
    out = {}
    runs = [(m, m, None) for m in MARGINS] + [("conformal, fallback", "conformal",
                                                PredictorConfig(fallback=True))]
    for name, margin, predictor_config in runs:
        cfg = margin_config(NMPCConfig.paper(), margin)
        traces, timing = sweep.monte_carlo(scenes, cfg, predictor_config=predictor_config)
        t = np.asarray(traces.t)[0]
        dp = np.asarray(traces.tracking_error)[0]
        out[name] = {"rms_tracking_after_10s_m": float(np.sqrt(np.mean(dp[t >= TRANSIENT] ** 2))),
                     "min_clearance_m": float(np.min(traces.clearance)),
                     "run_s": timing.run_s, "ms_per_step": 1e3 * timing.run_s / scene.steps}
        log(f"[rectangle] {name:19s}: RMS after 10 s "
            f"{1e3 * out[name]['rms_tracking_after_10s_m']:.1f} mm, least clearance "
            f"{1e3 * out[name]['min_clearance_m']:.2f} mm, "
            f"{out[name]['ms_per_step']:.2f} ms per step")
    return out


def figure(res, alpha, path):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, motions in zip(axes, ("random", "adversarial"), strict=True):
        for key, style in (("window fallback/max", "C0--"), ("window fallback/conformal", "C0-"),
                           ("rls fallback/max", "C1--"), ("rls fallback/conformal", "C1-")):
            m = res[motions][key]["miscoverage_by_lead"]
            ax.plot(np.arange(1, len(m) + 1), 100 * np.asarray(m), style, marker="o", label=key)
        ax.axhline(100 * alpha, color="k", linewidth=0.8)
        ax.set(title=f"{motions} scenes", xlabel="lead time j [samples]")
    axes[0].set_ylabel("miscoverage [%]")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--variants", action="store_true")
    args = ap.parse_args()
    enable_compilation_cache()
    log = lambda m: print(m, flush=True)  # noqa: E731
    alpha = float(PredictorConfig().miscoverage)
    res = {"meta": {"scenes": args.scenes, "duration_s": args.duration, "alpha": alpha,
                    "dtype": "float32", "transient_s": TRANSIENT}}
    out = ROOT / "experiments/out"
    out.mkdir(exist_ok=True)
    if args.variants:
        res["adversarial"] = family_rows("adversarial", args.scenes, args.duration, log,
                                         VARIANTS, ("off", "conformal"))
        write_json(out / "conformal_variants.json", res)
        return
    res["rectangle"] = rectangle(log)
    for motions in scenarios.MOTIONS:
        res[motions] = family_rows(motions, args.scenes, args.duration, log)
    write_json(out / "conformal.json", res)
    figure(res, alpha, ROOT / "docs/figures/conformal.png")


if __name__ == "__main__":
    main()
