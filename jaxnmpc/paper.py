"""The paper's experiments: the two closed-loop scenes (rectangle path, Figs. 4-7; moving
target, Figs. 10-16) and the predictor study (Figs. 8-9), each writing its figures and metrics.
Called by `jaxnmpc paper | simulate | predictor` and by experiments/.

`run_paper` runs both scenes in one compiled closed loop (`closed_loop.simulate` of scenes
padded by `closed_loop.pad`: the mode a traced flag, the shorter scene padded), so `jaxnmpc
paper` compiles it once
(docs/cache.md). Timing, plotting and file output happen here, outside every jitted function.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import cache, closed_loop, compiler, metrics, plotting, predictor, scenarios
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.output import write_json
from jaxnmpc.params import SAMPLING_PERIOD, ArmParams

__all__ = ["compare_methods", "COMPARE_STEPS", "COUNTS", "DROPOUT_FRACTION",
           "GAP", "METHODS", "report_predictor", "run_experiment", "run_paper", "run_predictor",
           "SETTINGS", "settings", "summary", "SUMMARY_ROWS", "TURN_AT", "TURN_STEP"]

SETTINGS = ("Np", "Nc", "iterations", "T", "Q", "R", "clearance_constraint", "d_safe")
COUNTS = ("Np", "Nc", "iterations")  # the settings that are ints


def _log_line(msg: str) -> None:
    print(msg, flush=True)


# --- one closed-loop scene ------------------------------------------------------------------------

def _default_float(tree):
    """Every float leaf in the library's float type: float32, or float64 under jax_enable_x64
    (`--precision`)."""
    dtype = jnp.result_type(float)

    def cast(x):
        return jnp.asarray(x, dtype) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x

    return jax.tree.map(cast, tree)


def _compiled(fn, args, kwargs, name, steps, config, progress):
    """fn compiled for these arguments, once per argument structure and shapes in this process:
    a second run of the same shapes (other weights, noise, seed, or the other paper scene)
    neither retraces nor recompiles. Returns (executable, trace_s, compile_s, loaded)."""
    signature = (fn, jax.tree.structure((args, kwargs)),
                 tuple(jax.typeof(x) for x in jax.tree.leaves((args, kwargs))))
    spent = {}

    def build():
        progress(f"[{name}] compiling the closed loop ({steps}, Np={config.Np}, "
                 f"Nc={config.Nc}) ...")
        t0 = time.perf_counter()
        lowered = cache.lower(fn, args, kwargs)
        spent["trace_s"] = time.perf_counter() - t0
        with cache.watch() as w:  # the compilation alone: XLA's, or a load from the cache
            run = lowered.compile()
        traced = "lowering loaded" if lowered.loaded else "traced"
        progress(f"[{name}] {traced} in {spent['trace_s']:.1f} s, {w.describe()}; running ...")
        spent.update(compile_s=spent["trace_s"] + w.seconds, loaded=w.loaded)
        return run

    run, built = cache.compiled(signature, build)
    if not built:
        progress(f"[{name}] the closed loop ({steps}) is already compiled")
        return run, 0.0, 0.0, False
    return run, spent["trace_s"], spent["compile_s"], spent["loaded"]


def run_experiment(name, scenario, config, out: Path, seed: int = 0, noise: float = 0.0,
                   animate: bool = True, progress: Callable[[str], None] = _log_line,
                   plant: str = "builtin", length: int | None = None,
                   predictor_config: predictor.PredictorConfig | None = None,
                   figures: bool = True) -> dict:
    """Simulate one scene, write its figures and return its metrics, in the library's float
    type (float32, or float64 under jax_enable_x64: `--precision`; docs/controller.md).

    plant: "builtin" (`closed_loop.simulate`, one compiled scan) or "mujoco" (MuJoCo integrates
    the arm between samples, `controller.step` decides every T: `mujoco_plant.simulate`).
    length: with the built-in plant, run the scene padded to this many steps
    (`closed_loop.pad`), in the program that scenes of either mode and of up to
    `length` steps share; the trace and metrics are the scene's own.
    predictor_config: the predictors' settings (default `PredictorConfig()`).
    figures: False writes the metrics only (no figures, no animation).
    """
    params = _default_float(ArmParams.paper())
    scenario, config = _default_float(scenario), _default_float(config)
    meas = closed_loop.MeasurementNoise(noise=jnp.asarray(noise, jnp.result_type(float)))
    key = jax.random.PRNGKey(seed)
    loaded, trace_s, compile_s = False, 0.0, 0.0
    if plant == "mujoco":
        from jaxnmpc import mujoco_plant

        progress(f"[{name}] compiling the controller ({scenario.steps} steps, "
                 f"Np={config.Np}, Nc={config.Nc}) ...")
        t0 = time.perf_counter()
        sample = mujoco_plant.compile_sample(scenario, config, params, key,
                                             predictor_config=predictor_config, measurement=meas)
        compile_s = time.perf_counter() - t0
        progress(f"[{name}] compiled in {compile_s:.1f} s; running (mujoco plant) ...")
        t0 = time.perf_counter()
        trace = mujoco_plant.simulate(scenario, config, params, key, measurement=meas,
                                      predictor_config=predictor_config, sample=sample)
    else:
        fn = closed_loop.simulate
        first = scenario if length is None else closed_loop.pad(scenario, length)
        steps = (f"{scenario.steps} steps" if length in (None, scenario.steps)
                 else f"{scenario.steps} of {length} steps")
        args = (first, config, params, key)
        kwargs = {"measurement": meas, "predictor_config": predictor_config}
        run, trace_s, compile_s, loaded = _compiled(fn, args, kwargs, name, steps, config,
                                                    progress)
        t0 = time.perf_counter()
        trace = jax.block_until_ready(run(*args, **kwargs))
    run_s = time.perf_counter() - t0
    progress(f"[{name}] ran {scenario.duration:g} s of simulated time in {run_s:.2f} s")
    trace = jax.tree.map(lambda x: np.asarray(x)[: scenario.steps], trace)  # a padded tail off
    if not all(np.all(np.isfinite(x)) for x in jax.tree.leaves(trace)
               if np.issubdtype(x.dtype, np.floating)):
        progress(f"[{name}] WARNING: non-finite values in the trace")
    wall = {"plant": plant, "precision": str(jnp.result_type(float)), "compile_s": compile_s,
            "trace_s": trace_s, "loaded_from_cache": loaded, "run_s": run_s,
            "wall_ms_per_closed_loop_step": 1e3 * run_s / scenario.steps}
    m = metrics.summary(trace, config, scenario.mode, wall=wall, T=scenario.T)
    write_json(out / f"{name}_metrics.json", m)
    if not figures:
        return m
    progress(f"[{name}] writing figures ...")
    _figures(name, scenario, trace, config, params, out, animate, progress)
    return m


def _figures(name, scenario, trace, config, params, out: Path, animate, progress) -> None:
    label = "rectangle path" if scenario.mode == "path" else "moving target"
    plotting.scene(out / f"{name}_scene.png", scenario, trace, params,
                   f"{label}: scene, desired and actual paths")
    plotting.coordinates(out / f"{name}_obstacle_coordinates.png", trace.t, trace.spheres[:, 0],
                         "moving obstacle, eq. (9)")
    if scenario.mode == "target":
        plotting.coordinates(out / f"{name}_target_coordinates.png", trace.t, trace.desired,
                             "moving target, eq. (10)")
    plotting.tracking(out / f"{name}_tracking.png", trace, f"{label}: desired vs actual")
    plotting.avoidance(out / f"{name}_clearance.png", trace, float(config.d_safe),
                       f"{label}: obstacle avoidance")
    plotting.predictions(out / f"{name}_nn_obstacle.png", trace, scenario, 0,
                         f"{label}: NN prediction of the moving obstacle")
    if scenario.mode == "target":
        plotting.predictions(out / f"{name}_nn_target.png", trace, scenario,
                             scenario.obstacles.sphere_count,
                             f"{label}: NN prediction of the target")
    plotting.joints(out / f"{name}_joints.png", trace, config, f"{label}: joints")
    plotting.manipulability(out / f"{name}_manipulability.png", trace,
                            f"{label}: distance to singularity")
    if animate:
        progress(f"[{name}] writing the animation ...")
        plotting.animate(out / f"{name}.gif", scenario, trace, params, label)


# --- the printed table ----------------------------------------------------------------------------

def _cell(m: dict, key: str, scale: float) -> str:
    """One metric for a printed table; a missing one says why (docs/metrics.md)."""
    if key not in m:
        return "-"
    v = m[key]
    if v is not None:
        return f"{v * scale:.2f}" if isinstance(v, float) else str(v)
    if m.get("nonfinite_steps"):
        return "n/a (non-finite run)"
    if key.startswith("capture") or key.endswith("after_capture_m"):
        return "n/a (not captured)"
    if key == "max_nn_horizon_error_after_k40_m":
        return f"n/a (no sample at k >= {m['horizon_error_from_step']})"
    return f"n/a (no sample at t >= {m['transient_s']:g} s)"


SUMMARY_ROWS = [("RMS tracking error after 10 s [mm]", "rms_tracking_error_m", 1e3),
                ("max tracking error after 10 s [mm]", "max_tracking_error_m", 1e3),
                ("min true clearance [mm]", "min_clearance_m", 1e3),
                ("steps in collision", "collision_steps", 1),
                ("capture time [s]", "capture_time_s", 1),
                ("max NN horizon error after k=40 [mm]", "max_nn_horizon_error_after_k40_m", 1e3),
                ("max |qd| / bound", None, None), ("max |V| [V]", None, None),
                ("min manipulability", "min_manipulability", 1),
                ("ms per closed-loop step", "wall_ms_per_closed_loop_step", 1),
                ("compile [s]", "compile_s", 1)]


def summary(results: dict) -> str:
    """The scenes' main metrics as a text table, one column per scene."""
    rows = [("", *results)]
    for label, key, scale in SUMMARY_ROWS:
        row = [label]
        for m in results.values():
            if key is None and label.startswith("max |qd|"):
                ratio = np.divide(np.asarray(m["max_joint_speed_rad_s"], float),
                                  m["joint_speed_bound_rad_s"])
                row.append(f"{np.max(ratio):.3f}" if np.isfinite(ratio).all() else "n/a")
            elif key is None:
                v = np.asarray(m["max_voltage_V"], float)
                row.append(f"{np.max(v):.2f}" if np.isfinite(v).all() else "n/a")
            else:
                row.append(_cell(m, key, scale))
        rows.append(tuple(row))
    width = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, width, strict=True)) for r in rows)


def settings(config) -> dict:
    """The controller settings a metrics file records, each number as the shortest decimal
    that its own precision reads back (0.05 in float32 too, not 0.05000000074505806)."""
    def number(x):
        x = np.asarray(x)
        return float(str(x.item() if x.dtype == np.float64 else np.float32(x)))

    return {name: number(getattr(config, name)) if name not in COUNTS
            else getattr(config, name) for name in SETTINGS}


# --- both experiments -------------------------------------------------------------------------

def run_paper(out: Path, Np: int = 5, Nc: int = 2, seed: int = 0,
              duration_rectangle: float = 90.0, duration_target: float = 60.0,
              predictor_steps: int = 200, animate: bool = True,
              iterations: int = NMPCConfig.iterations,
              log: Callable[[str], None] = _log_line) -> dict:
    """Both scenes at `NMPCConfig.paper()` in one compiled closed loop, then the predictor
    study: figures, `metrics.json` and the printed summary."""
    t0 = time.perf_counter()
    config = NMPCConfig.paper(Np=Np, Nc=Nc, iterations=iterations)
    scenes = {"rectangle": scenarios.rectangle(duration=duration_rectangle),
              "moving_target": scenarios.moving_target(duration=duration_target)}
    length = max(s.steps for s in scenes.values())
    results = {name: run_experiment(name, scene, config, out, seed=seed, animate=animate,
                                    progress=log, length=length)
               for name, scene in scenes.items()}
    log("[predictor] Figs. 8-9: predictor accuracy and training time ...")
    # the two online updates' comparison is `jaxnmpc predictor`'s, not the paper's
    results_pred = run_predictor(out, steps=predictor_steps, compare=False)
    report = {"experiments": results, "predictor": results_pred,
              "settings": {**settings(config), "window": 100}}
    write_json(out / "metrics.json", report)
    log("\n" + summary(results))
    log(f"\nwrote {out}/ in {time.perf_counter() - t0:.0f} s")
    return report


# --- the predictor experiment (Figs. 8-9) ---------------------------------------------------------

def _reduce(f, x) -> float | None:
    """f(x) as a float; None for an empty window or a non-finite value."""
    return metrics.finite_or_none(f(x)) if np.size(x) else None


def _predictor_run(cfg, path, steps: int, horizon: int):
    """One predictor fed the motion sample by sample: (max error over the horizon (steps,),
    update time [ms] (steps,), predictions (steps, horizon, 3))."""
    update = compiler.jit(predictor.update)
    predict = compiler.jit(predictor.predict, static_argnums=1)
    s = predictor.init(cfg, jax.random.PRNGKey(0), jnp.float32)
    jax.block_until_ready(update(s, path[0]))  # compile
    e, ms, p = [], [], []
    for k in range(steps):
        t0 = time.perf_counter()
        s = jax.block_until_ready(update(s, path[k]))
        ms.append(1e3 * (time.perf_counter() - t0))
        ph = np.asarray(predict(s, horizon))
        p.append(ph)
        e.append(float(np.max(np.linalg.norm(ph - np.asarray(path[k + 1:k + 1 + horizon]),
                                             axis=1))))
    return np.array(e), np.array(ms), np.array(p)


def run_predictor(out: Path, steps: int = 200, horizon: int = 5, window: int = 100,
                  compare: bool = True) -> dict:
    """NN (this project's scaling, trained by either update, and the paper's plain form) against
    constant-velocity and constant-acceleration extrapolation on motions (9) and (10); training
    time per sample; with `compare`, also `compare_methods` (as "methods")."""
    T = SAMPLING_PERIOD
    t = scenarios.sample_times(steps + horizon + 1, T)
    motions = {"obstacle_eq9": scenarios.paper_obstacle, "target_eq10": scenarios.paper_target}
    kinds = {"NN (increment scaling)": predictor.PredictorConfig(window=window),
             "NN, recursive least squares": predictor.PredictorConfig(method="rls"),
             "NN (paper's plain form)": predictor.PredictorConfig(window=window, scaling="plain"),
             "constant velocity": predictor.PredictorConfig(kind="cv"),
             "constant acceleration": predictor.PredictorConfig(kind="ca")}
    results = {}
    for mname, fn in motions.items():
        path = jax.vmap(fn)(t).astype(jnp.float32)
        errs, times, preds = {}, {}, {}
        for kname, cfg in kinds.items():
            errs[kname], times[kname], preds[kname] = _predictor_run(cfg, path, steps, horizon)
        after = slice(metrics.HORIZON_ERROR_FROM_STEP, None)  # empty for a short run
        results[mname] = {k: {"horizon_error_from_step": metrics.HORIZON_ERROR_FROM_STEP,
                              "max_horizon_error_after_k40_m": _reduce(np.max, v[after]),
                              "median_horizon_error_after_k40_m": _reduce(np.median, v[after]),
                              "median_update_ms": float(np.median(times[k]))}
                          for k, v in errs.items()}
        plotting.predictor_accuracy(out / f"predictor_{mname}.png", np.asarray(path), preds,
                                    errs, horizon, T, f"predictions of {mname.replace('_', ' ')}")
        plotting.training_time(out / f"predictor_{mname}_training_time.png",
                               [times[k] for k in kinds if k.startswith("NN")],
                               [k for k in kinds if k.startswith("NN")],
                               f"training time per sample, {mname.replace('_', ' ')} "
                               f"(N = {window})")
    if compare and steps >= COMPARE_STEPS:
        results["methods"] = compare_methods(steps, horizon)
    elif compare:
        _log_line(f"(the online updates' comparison needs --steps >= {COMPARE_STEPS}: skipped)")
    write_json(out / "predictor.json", results)
    return results


# --- the two online updates compared (docs/predictor.md) ------------------------------------------

# the compared predictors, as `PredictorConfig` fields (built when run: no array at import)
METHODS = {"window": {}, "rls": {"method": "rls"}, "cv": {"kind": "cv"}, "ca": {"kind": "ca"},
           "window fallback": {"fallback": True}}  # scoring the horizon's leads (below)
TURN_AT, TURN_STEP = 100, (0.02, -0.01, 0.0)  # an abrupt change of velocity [m per sample]
DROPOUT_FRACTION, GAP = 0.1, (120, 130)  # samples missing at random; a gap of 5 s
COMPARE_STEPS = GAP[1] + 22  # the last sample the comparison scores


def _lead_errors(cfg, path, truth, key, horizon):
    """One predictor fed `path` (K + horizon, 3; NaN = missing): the error of its forecast at
    each sample and lead, |p(k + j | k) - truth(k + j)|, (K, horizon)."""
    def body(s, k):
        s = predictor.update(s, path[k])
        ahead = jax.lax.dynamic_slice(truth, (k + 1, 0), (horizon, 3))
        return s, jnp.linalg.norm(predictor.predict(s, horizon) - ahead, axis=1)

    steps = path.shape[0] - horizon
    return jax.lax.scan(body, predictor.init(cfg, key, path.dtype), jnp.arange(steps))[1]


def compare_methods(steps: int = 200, horizon: int = 5, seeds: int = 8,
                    random_motions: int = 16) -> dict:
    """The sliding window's Levenberg-Marquardt fit against the recursive least-squares update
    (and the constant-velocity and -acceleration baselines) on the paper's motions, on random
    motions of the scenario generator, after an abrupt turn (a velocity added from sample
    TURN_AT on), with 10% of samples missing at random, and after a 10-sample gap (forecasts
    from the third sample after it); each run over `seeds` initial weights. Errors in m: the
    median over seeds (and motions) of each run's maximum after k = 40, at each lead time
    1..horizon."""
    if steps < COMPARE_STEPS:
        raise ValueError(f"compare_methods: steps must be >= {COMPARE_STEPS} (the gap's "
                         f"scoring ends there), got {steps}")
    t = scenarios.sample_times(steps + horizon + 1, SAMPLING_PERIOD)
    _, eq9, phase = scenarios.random_scenes(7, random_motions, 30.0)
    paths = {"obstacle_eq9": jax.vmap(scenarios.paper_obstacle)(t)[None],
             "target_eq10": jax.vmap(scenarios.paper_target)(t)[None],
             "random": jax.vmap(lambda p, ph: jax.vmap(
                 lambda tt: scenarios.eq9_family(tt, p, ph))(t))(eq9, phase)}
    base = np.asarray(paths["obstacle_eq9"][0])
    turned = base.copy()
    after = np.arange(turned.shape[0]) >= TURN_AT
    turned[after] += np.cumsum(after)[after, None] * np.array(TURN_STEP)
    dropped = base.copy()
    dropped[np.random.default_rng(0).random(dropped.shape[0]) < DROPOUT_FRACTION] = np.nan
    gapped = base.copy()
    gapped[GAP[0]:GAP[1]] = np.nan
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    first = metrics.HORIZON_ERROR_FROM_STEP
    out = {"steps": steps, "seeds": seeds, "random_motions": random_motions,
           "turn_at": TURN_AT, "dropout_fraction": DROPOUT_FRACTION, "gap": list(GAP)}
    for name, fields in METHODS.items():
        # the fallback picks by scored errors: it scores the leads compared here
        cfg = predictor.PredictorConfig(**fields, **({"error_horizon": horizon}
                                                     if fields.get("fallback") else {}))
        lead_errors = functools.partial(_lead_errors, cfg, horizon=horizon)
        run = compiler.jit(jax.vmap(jax.vmap(lead_errors, (None, None, 0)), (0, 0, None)))
        row = {}
        for motion, p in paths.items():
            p = jnp.asarray(p, jnp.float32)
            e = np.asarray(run(p, p, keys))[:, :, first:]  # (motions, seeds, K, lead)
            row[motion] = np.median(e.max(axis=2), axis=(0, 1)).tolist()
        truth = jnp.asarray(turned[None], jnp.float32)
        e = np.asarray(run(truth, truth, keys))[0]
        row["after_turn_20_samples"] = np.median(e[:, TURN_AT:TURN_AT + 20].max(axis=1),
                                                 axis=0).tolist()
        row["20_to_40_samples_after_turn"] = np.median(
            e[:, TURN_AT + 20:TURN_AT + 40].max(axis=1), axis=0).tolist()
        truth = jnp.asarray(base[None], jnp.float32)
        e = np.asarray(run(jnp.asarray(dropped[None], jnp.float32), truth, keys))[0]
        row["with_dropouts"] = np.median(e[:, first:].max(axis=1), axis=0).tolist()
        # forecasts from the third sample after the gap on, when the history is measured again
        e = np.asarray(run(jnp.asarray(gapped[None], jnp.float32), truth, keys))[0]
        row["after_gap"] = np.median(e[:, GAP[1] + 2:GAP[1] + 22].max(axis=1), axis=0).tolist()
        out[name] = row
    return out


def _report_methods(results: dict, log: Callable[[str], None] = _log_line) -> None:
    """The comparison as a table: max error [mm] at lead 1 and at the last lead."""
    cases = [k for k, v in results.items() if isinstance(v, dict)]
    rows = list(results[cases[0]])
    log(f"\nonline updates compared (median over {results['seeds']} seeds of each run's max "
        f"error; lead 1 / lead 5, mm)")
    log(f"  {'case':28s}" + "".join(f"{c:>16s}" for c in cases))
    for r in rows:
        log(f"  {r:28s}" + "".join(f"{1e3 * results[c][r][0]:7.2f} /{1e3 * results[c][r][-1]:7.2f}"
                                  for c in cases))


def report_predictor(results: dict, log: Callable[[str], None] = _log_line) -> None:
    """The predictor study's main figure per motion and method, one line each."""
    for motion, rows in results.items():
        if motion == "methods":
            _report_methods(rows, log)
            continue
        log(f"\n{motion}: max 5-step error after k = 40")
        for name, r in rows.items():
            e = r["max_horizon_error_after_k40_m"]
            err = (f"{1e3 * e:8.2f} mm" if e is not None
                   else f"n/a (no sample at k >= {r['horizon_error_from_step']})")
            log(f"  {name:26s} {err}   update {r['median_update_ms']:.3f} ms")
