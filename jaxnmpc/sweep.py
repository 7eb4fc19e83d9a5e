"""Closed-loop sweeps: every point of a grid of traced settings in one compiled, vmapped call;
horizons (array shapes) one compile per (N_p, N_c) pair, cached. With `length`, a scene runs
padded in the program that scenes of either mode and of up to `length` steps share
(`closed_loop.pad`), so a sweep of the other paper scene reuses it.

Grid axes (any subset, one value per grid point):
  - any traced scalar of `NMPCConfig` (Q, R, d_safe, clearance_constraint, ...);
  - "noise", "dropout", "outlier": the obstacle and target `MeasurementNoise`;
  - "obstacle_speed": time scale of the sphere trajectories (1 = as given; docs/sweeps.md);
  - "mass_scale": the plant's link masses times this (model mismatch; the model is unchanged).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import cache, closed_loop, metrics, nmpc
from jaxnmpc.batching import Timing, map_batched
from jaxnmpc.output import write_csv, write_json
from jaxnmpc.params import ArmParams
from jaxnmpc.predictor import PredictorConfig
from jaxnmpc.scenarios import Scenario, time_scaled_spheres

__all__ = ["AXES", "check_grid", "grid", "horizons", "MEASUREMENT_AXES", "metric_rows",
           "monte_carlo", "pareto_front", "SCALAR_METRICS", "SCENE_AXES", "sweep", "UNSWEPT",
           "write_table"]

MEASUREMENT_AXES = ("noise", "dropout", "outlier")
SCENE_AXES = ("obstacle_speed", "mass_scale")
AXES = nmpc.SCALARS + MEASUREMENT_AXES + SCENE_AXES
# config fields the scene must agree with: a swept value would change the controller's model
# alone (the scene's samples, path and plant step are made at its own period)
UNSWEPT = ("T",)


def grid(**axes: Sequence[float]) -> dict[str, np.ndarray]:
    """The Cartesian product of the given axes: {name: (P,)} with P the product of lengths."""
    names = list(axes)
    points = list(itertools.product(*(np.atleast_1d(np.asarray(axes[n], float)) for n in names)))
    return {n: np.array([p[i] for p in points]) for i, n in enumerate(names)}


def check_grid(points: Mapping[str, np.ndarray]) -> int:
    """Validate the axis names and values; the number of points."""
    if not points:
        raise ValueError("grid: needs at least one axis")
    sizes = set()
    for name, values in points.items():
        if name in UNSWEPT:
            raise ValueError(f"grid.{name}: cannot be swept: the scene is sampled at its own "
                             f"period (Scenario.T); make a scene per period and run each")
        if name not in AXES:
            raise ValueError(f"grid: unknown axis {name!r}; expected one of {AXES}")
        v = np.asarray(values, float)
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"grid.{name}: expected a 1-D array of finite numbers, got {values!r}")
        if name in ("obstacle_speed", "mass_scale") and np.any(v <= 0):
            raise ValueError(f"grid.{name}: must be > 0")
        sizes.add(v.shape[0])
    if len(sizes) != 1:
        raise ValueError(f"grid: every axis needs one value per point, got lengths {sizes}")
    return sizes.pop()


def _check_horizons(config: nmpc.NMPCConfig, points: Mapping[str, np.ndarray]) -> None:
    """Each point's traced horizons (`steps_used`, `moves_used`) valid for the padded config,
    checked as a config of their own (the field named in the error)."""
    given = [k for k in ("steps_used", "moves_used") if k in points]
    for i in range(check_grid(points) if given else 0):
        config.replace(**{k: float(points[k][i]) for k in given})


def _apply_point(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams,
                measurement: closed_loop.MeasurementNoise, point: Mapping[str, jax.Array]):
    """Set one grid point's values.

    Args:
      point: axis name -> () value of this point: an `nmpc.SCALARS` weight or bound, a
        `MEASUREMENT_AXES` fault rate, or a `SCENE_AXES` change (`obstacle_speed`, `mass_scale`).

    Returns:
      (scenario, config, plant_params, measurement) with the point's values set.
    """
    cfg = config.replace(**{k: jnp.asarray(v, config.Q.dtype) for k, v in point.items()
                            if k in nmpc.SCALARS})
    meas = measurement._replace(**{k: v for k, v in point.items() if k in MEASUREMENT_AXES})
    plant = params
    if "mass_scale" in point:
        plant = params.replace(masses=params.masses * point["mass_scale"])
    if "obstacle_speed" in point:
        scenario = time_scaled_spheres(scenario, point["obstacle_speed"])
    return scenario, cfg, plant, meas


def _item_point(config, params, measurement, item):
    """_apply_point for one batch item: its scene and every other key as the point."""
    point = {k: v for k, v in item.items() if k != "scene"}
    return _apply_point(item["scene"], config, params, measurement, point)


def _run(shared, item, oracle: bool = False) -> closed_loop.Trace:
    """One item's run; with a padded scene's mode and step count at the end of `shared`
    (shared by every item: real branches under vmap), the item's scene is run padded."""
    config, params, key, pcfg, measurement, *padding = shared
    scenario, cfg, plant, meas = _item_point(config, params, measurement, item)
    scene = closed_loop.Padded(scenario, *padding) if padding else scenario
    return closed_loop.simulate(scene, cfg, params, key, plant_params=plant,
                                predictor_config=pcfg, measurement=meas, oracle=oracle)


def _run_oracle(shared, item) -> closed_loop.Trace:
    """`_run` with the objects' true future positions in place of the predictions (a function
    of its own: it keys a program of its own)."""
    return _run(shared, item, oracle=True)


def _shared(config, params, key, predictor_config, measurement, dtype):
    params = ArmParams.paper() if params is None else params
    return (config.astype(dtype), params.astype(dtype),
            jax.random.PRNGKey(0) if key is None else key,
            PredictorConfig() if predictor_config is None else predictor_config,
            closed_loop.MeasurementNoise() if measurement is None else measurement)


def sweep(scenario: Scenario, config: nmpc.NMPCConfig, points: Mapping[str, np.ndarray], *,
          params: ArmParams | None = None, key=None, predictor_config=None, measurement=None,
          chunk: int | None = None, devices=None, length: int | None = None,
          oracle: bool = False) -> tuple[closed_loop.Trace, Timing]:
    """Simulate the scenario at every grid point, vmapped (and sharded) in compiled chunks.

    length: run the scene padded to this many steps (`closed_loop.pad`), in the program that
      scenes of either mode and of up to `length` steps share; the traces are the scene's own.
    oracle: the controller sees the objects' true future positions (`closed_loop.simulate`).

    Returns:
      (Trace with a leading grid axis P, as NumPy arrays; Timing).
    """
    n = check_grid(points)
    if length is None:
        scenes = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), scenario)
        return monte_carlo(scenes, config, points, params=params, key=key,
                           predictor_config=predictor_config, measurement=measurement,
                           chunk=chunk, devices=devices, oracle=oracle)
    padded = closed_loop.pad(scenario, length)
    dtype = jnp.result_type(scenario.desired)
    batch = {"scene": jax.tree.map(lambda x: np.broadcast_to(x, (n,) + np.shape(x)),
                                   padded.scenario),
             **{k: np.asarray(v, dtype) for k, v in points.items()}}
    shared = (*_shared(config, params, key, predictor_config, measurement, dtype),
              padded.tracked, padded.steps)
    traces, timing = map_batched(_run_oracle if oracle else _run, shared, batch, chunk=chunk,
                                 devices=devices)
    return jax.tree.map(lambda x: x[:, : scenario.steps], traces), timing


def monte_carlo(scenarios: Scenario, config: nmpc.NMPCConfig,
                points: Mapping[str, np.ndarray] | None = None, *, params=None, key=None,
                predictor_config=None, measurement=None, chunk=None,
                devices=None, oracle: bool = False) -> tuple[closed_loop.Trace, Timing]:
    """Simulate a batch of scenarios (a Scenario whose leaves have a leading axis B), each at
    its own grid point when `points` (B values per axis) is given; with `oracle`, the
    controller sees the objects' true future positions (`closed_loop.simulate`).

    Returns:
      (Trace with a leading axis B, as NumPy arrays; Timing).
    """
    dtype = jnp.result_type(scenarios.desired)
    if points:
        check_grid(points)
        _check_horizons(config, points)
    batch = {"scene": scenarios, **{k: np.asarray(v, dtype) for k, v in (points or {}).items()}}
    shared = _shared(config, params, key, predictor_config, measurement, dtype)
    return map_batched(_run_oracle if oracle else _run, shared, batch, chunk=chunk,
                       devices=devices)


def horizons(scenario: Scenario, config: nmpc.NMPCConfig,
             pairs: Sequence[tuple[int, int]], points: Mapping[str, np.ndarray] | None = None,
             progress: Callable[[str], None] | None = None, separate: bool = False,
             **kwargs) -> list[dict]:
    """Sweep (N_p, N_c) pairs, each over `points` (default: the config's own weights).

    One compiled program serves every pair: the problem is padded to the largest N_p and N_c
    (`NMPCConfig.steps_used`, `moves_used`, traced), and every pair and point is one item of one
    vmapped batch, each equal to its own pair's run to rounding. Its time is the batch's, each
    row's `run_s` the batch's run time. `separate=True` compiles a program per pair instead (its
    own time per step; cached). `kwargs` go to `sweep` (`length=`: scenes of both modes share
    the program). Returns one row per pair and point, with compile and run times."""
    points = points or {"Q": np.array([float(config.Q)])}
    n = check_grid(points)
    # each pair's own config: valid on its own (a bad pair names the field), and its metrics'
    configs = [config.replace(Np=int(Np), Nc=int(Nc)) for Np, Nc in pairs]
    if separate:
        runs = []
        for i, ((Np, Nc), cfg) in enumerate(zip(pairs, configs, strict=True)):
            with cache.watch() as w:
                trace, timing = sweep(scenario, cfg, points, **kwargs)
            if progress:
                progress(f"[{i + 1}/{len(pairs)}] Np={Np} Nc={Nc}: "
                         f"{w.describe(timing.compile_s)}, run {timing.run_s:.1f} s "
                         f"({w.seconds:.1f} s)")
            runs.append((trace, timing))
    else:
        Np_max, Nc_max = (max(int(p[k]) for p in pairs) for k in (0, 1))
        padded = config.replace(Np=Np_max, Nc=Nc_max)
        grid_points = {**{k: np.tile(np.asarray(v, float), len(pairs)) for k, v in points.items()},
                       "steps_used": np.repeat([float(p[0]) for p in pairs], n),
                       "moves_used": np.repeat([float(p[1]) for p in pairs], n)}
        with cache.watch() as w:
            trace, timing = sweep(scenario, padded, grid_points, **kwargs)
        if progress:
            progress(f"{len(pairs)} pairs x {n} points in one program (Np={Np_max}, "
                     f"Nc={Nc_max}, padded): {w.describe(timing.compile_s)}, run "
                     f"{timing.run_s:.1f} s ({w.seconds:.1f} s)")
        runs = [(jax.tree.map(lambda x, i=i: x[i * n:(i + 1) * n], trace), timing)
                for i in range(len(pairs))]
    rows = []
    for (Np, Nc), cfg, (trace, timing) in zip(pairs, configs, runs, strict=True):
        for row in metric_rows(trace, cfg, scenario.mode, points, T=scenario.T):
            rows.append({"Np": Np, "Nc": Nc, **row, "compile_s": timing.compile_s,
                         "run_s": timing.run_s, "shared_program": not separate})
    return rows


# a window's figure is None when the run does not reach it; its window stands beside it
SCALAR_METRICS = ("transient_s", "rms_tracking_error_m", "max_tracking_error_m",
                  "final_tracking_error_m", "min_clearance_m", "collision_steps",
                  "min_manipulability", "fallback_steps", "converged_fraction",
                  "unconverged_steps", "infeasible_steps", "stalled_steps", "shifted_steps",
                  "unsafe_steps", "mean_iterations",
                  "max_predicted_violation", "nonfinite_steps", "horizon_error_from_step",
                  "max_nn_horizon_error_after_k40_m", "capture_time_s",
                  "rms_distance_after_capture_m")


def metric_rows(traces: closed_loop.Trace, config: nmpc.NMPCConfig, mode: str,
                points: Mapping[str, np.ndarray] | None = None, transient: float = 10.0,
                T: float | None = None) -> list[dict]:
    """One tidy row per batch element: the grid values and the closed-loop metrics
    (`metrics.summary`; T the sampling period, needed for one-step runs)."""
    n = traces.t.shape[0]
    rows = []
    for i in range(n):
        tr = jax.tree.map(lambda x, i=i: x[i], traces)
        m = metrics.summary(tr, config, mode, transient, T=T)
        row = {k: float(v[i]) for k, v in (points or {}).items()}
        row.update({k: m[k] for k in SCALAR_METRICS if k in m})
        row["max_joint_speed_ratio"] = metrics.finite_or_none(np.max(
            np.asarray(m["max_joint_speed_rad_s"], float)
            / np.asarray(m["joint_speed_bound_rad_s"])))
        row["max_voltage_V"] = metrics.finite_or_none(np.max(np.asarray(m["max_voltage_V"], float)))
        rows.append(row)
    return rows


def write_table(rows: list[dict], stem: Path, meta: dict | None = None) -> None:
    """`stem`.csv (one row per point) and `stem`.json ({"meta": ..., "rows": [...]}), atomic."""
    write_csv(stem.with_suffix(".csv"), rows)
    write_json(stem.with_suffix(".json"), {"meta": meta or {}, "rows": rows})


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the points not dominated when minimising x and maximising y, sorted by x;
    a point without both values (NaN) is on no front."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    order = np.lexsort((-y, x))
    front, best = [], -np.inf
    for i in order[np.isfinite(x[order]) & np.isfinite(y[order])]:
        if y[i] > best:
            front.append(i)
            best = y[i]
    return np.array(front, int)
