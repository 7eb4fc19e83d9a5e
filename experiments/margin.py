"""The prediction margin (docs/predictor.md, docs/nmpc.md): true clearance and tracking with and
without it, on both paper scenes (`jaxnmpc paper` settings, 90 s and 60 s) and on random scenes
(`sweep.monte_carlo`); figures in docs/figures/, figures printed and written to
experiments/out/margin.json.

    python experiments/margin.py [--scenes 256] [--duration 30]
"""

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import closed_loop, compiler, metrics, plotting, scenarios, sweep
from jaxnmpc.cache import enable_compilation_cache
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.output import write_json
from jaxnmpc.params import ArmParams
from jaxnmpc.predictor import PredictorConfig

ROOT = Path(__file__).resolve().parent.parent
TRANSIENT = 10.0  # [s] RMS tracking after it, as `jaxnmpc paper` reports it
RUNS = {"without margin": 0.0, "with margin": 1.0}


def estimate_from_trace(forecasts, measured, window):
    """The error estimate e_j the controller held at each sample, from the forecasts it used
    (K, L, 3) and the measurements (K, 3) (all accepted: exact measurements), by the
    definition of docs/predictor.md (the first sample's standstill forecast not scored); and the
    error each forecast turned out to have: both (K, L).
    """
    K, L, _ = forecasts.shape
    scored = np.full((K, L), np.nan)  # error of lead j scored at sample k
    actual = np.full((K, L), np.nan)  # error of the forecast made at k, for k + j
    for j in range(1, L + 1):
        err = np.linalg.norm(forecasts[: K - j, j - 1] - measured[j:], axis=-1)
        actual[: K - j, j - 1] = err
        scored[j + 1:, j - 1] = err[1:]
    estimate = np.zeros((K, L))
    for k in range(K):
        rows = scored[max(0, k - window + 1): k + 1]
        estimate[k] = np.nan_to_num(np.nanmax(np.where(np.isnan(rows), -np.inf, rows), axis=0),
                                    neginf=0.0)
    return estimate, actual


def paper_scenes(log):
    f32 = lambda tree: jax.tree.map(  # noqa: E731
        lambda x: jnp.asarray(x, jnp.float32) if getattr(x, "dtype", None) == jnp.float64 else x,
        tree)
    params = f32(ArmParams.paper())
    base = f32(NMPCConfig.paper(prediction_margin=0.0))
    key = jax.random.PRNGKey(0)
    meas = closed_loop.MeasurementNoise(noise=jnp.float32(0.0))
    out, curves = {}, {}
    for name, scene in (("rectangle", scenarios.rectangle(90.0)),
                        ("moving_target", scenarios.moving_target(60.0))):
        scene = f32(scene)
        t0 = time.perf_counter()
        run = compiler.jit(closed_loop.simulate).lower(scene, base, params, key,
                                                       measurement=meas).compile()
        log(f"[{name}] compiled in {time.perf_counter() - t0:.0f} s")
        out[name], curves[name] = {}, {}
        for label, on in RUNS.items():
            cfg = base.replace(prediction_margin=jnp.float32(on))
            trace = jax.tree.map(np.asarray, run(scene, cfg, params, key, measurement=meas))
            m = metrics.summary(trace, cfg, scene.mode, transient=TRANSIENT, T=scene.T)
            d_safe = float(cfg.d_safe)
            forecasts = trace.predicted_spheres[:, 0]
            est, actual = estimate_from_trace(forecasts, trace.spheres[:, 0],
                                              PredictorConfig().error_window)
            ok = np.isfinite(actual)
            row = {"min_clearance_m": m["min_clearance_m"],
                   "steps_below_d_safe": int(np.sum(trace.clearance < d_safe)),
                   "rms_tracking_after_10s_m": m["rms_tracking_error_m"],
                   "max_sphere_horizon_error_m": float(np.max(trace.horizon_error[:, 0])),
                   "max_margin_m": float(np.max(np.minimum(est, float(cfg.margin_cap)))
                                         * on),
                   "estimate_covers_fraction": float(np.mean(actual[ok] <= est[ok]))}
            out[name][label] = row
            curves[name][label] = (trace.t, trace.clearance)
            log(f"[{name}] {label}: min clearance {1e3 * row['min_clearance_m']:.2f} mm, "
                f"{row['steps_below_d_safe']} steps below d_safe, RMS after 10 s "
                f"{1e3 * row['rms_tracking_after_10s_m']:.2f} mm, max margin "
                f"{1e3 * row['max_margin_m']:.2f} mm, e_j covers "
                f"{row['estimate_covers_fraction']:.3f} of the forecasts")
            if name == "rectangle" and on:
                plotting.error_estimate(
                    ROOT / "docs/figures/margin_error_estimate.png", trace.t, est, actual,
                    (1, base.Np), "rectangle, with margin: sphere predictor's e_j vs its error")
    plotting.clearance_runs(ROOT / "docs/figures/margin_clearance.png", curves,
                            float(base.d_safe), "true clearance")
    return out


def monte_carlo(n, duration, log):
    t0 = time.perf_counter()
    scenes, _, _ = scenarios.random_scenes(0, n, duration)
    log(f"[monte-carlo] {n} scenes of {duration:g} s generated in {time.perf_counter() - t0:.0f} s")
    out = {}
    for label, on in RUNS.items():
        cfg = NMPCConfig.paper(prediction_margin=on)
        traces, timing = sweep.monte_carlo(scenes, cfg)
        rows = sweep.metric_rows(traces, cfg, "path", transient=TRANSIENT, T=scenes.T)
        clear = np.asarray(traces.clearance)  # (n, K)
        rms = np.array([np.nan if r["rms_tracking_error_m"] is None else r["rms_tracking_error_m"]
                        for r in rows])
        d_safe = float(cfg.d_safe)
        row = {"fraction_of_steps_below_d_safe": float(np.mean(clear < d_safe)),
               "scenes_below_d_safe": int(np.sum(np.min(clear, axis=1) < d_safe)),
               "scenes_in_collision": int(np.sum(np.min(clear, axis=1) <= 0)),
               "min_clearance_m": float(np.min(clear)),
               "rms_tracking_after_10s_mean_m": float(np.nanmean(rms)),
               "rms_tracking_after_10s_median_m": float(np.nanmedian(rms)),
               "compile_s": timing.compile_s, "run_s": timing.run_s}
        out[label] = row
        log(f"[monte-carlo] {label}: {100 * row['fraction_of_steps_below_d_safe']:.3f}% of steps "
            f"below d_safe, {row['scenes_below_d_safe']} / {n} scenes, min clearance "
            f"{1e3 * row['min_clearance_m']:.2f} mm, RMS after 10 s mean "
            f"{1e3 * row['rms_tracking_after_10s_mean_m']:.2f} mm, median "
            f"{1e3 * row['rms_tracking_after_10s_median_m']:.2f} mm (compile "
            f"{timing.compile_s:.0f} s, run {timing.run_s:.0f} s)")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--skip-paper", action="store_true")
    args = ap.parse_args()
    enable_compilation_cache()
    log = lambda m: print(m, flush=True)  # noqa: E731
    res = {"meta": {"transient_s": TRANSIENT, "dtype": "float32"}}
    if not args.skip_paper:
        res["paper"] = paper_scenes(log)
    if args.scenes:
        res["monte_carlo"] = {"scenes": args.scenes, "duration_s": args.duration,
                              **monte_carlo(args.scenes, args.duration, log)}
    out = ROOT / "experiments/out"
    out.mkdir(exist_ok=True)
    write_json(out / "margin.json", res)


if __name__ == "__main__":
    main()
