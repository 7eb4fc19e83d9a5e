"""The oracle ladder: the closed loop beside the same loop improved one piece at a time, so
that its tracking error can be split into what the scene forces and what each piece costs.

Rungs (`RUNGS`), each keeping the controller's true-clearance bound and every other setting:
  controller      the controller as configured (online predictors, its horizons and budget);
  true_positions  (a) the objects' true future positions instead of the predictions;
  horizon_10/20   (b) and N_p = N_c = 10 or 20 (the same T: a 5- or 10-s horizon);
  converged       (c) and the longest horizon's solves given a large iteration budget.
The gap controller -> true_positions is the predictor's cost, true_positions -> horizon_20 the
short horizon's, horizon_20 -> converged the solver budget's; what is left the scene forces
(a sphere across the path) under this cost and bound. docs/oracle.md.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np

from jaxnmpc import sweep
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.scenarios import Scenario

__all__ = ["COLUMNS", "CONVERGED_ITERATIONS", "CONVERGED_QP_ITERATIONS", "NAMES", "run", "Rung",
           "rung_config", "rung_rows", "RUNGS", "select", "summary"]

CONVERGED_ITERATIONS = 100  # SQP steps of the last rung (the preset's 12 stop some solves short)
CONVERGED_QP_ITERATIONS = 20  # interior-point steps per QP there (the preset's 12)


class Rung(NamedTuple):
    name: str
    oracle: bool  # the objects' true future positions instead of the predictions
    horizon: int | None  # N_p = N_c at the same T; None: the controller's own
    converged: bool  # CONVERGED_ITERATIONS SQP steps (CONVERGED_QP_ITERATIONS per QP)


RUNGS = (Rung("controller", False, None, False),
         Rung("true_positions", True, None, False),
         Rung("horizon_10", True, 10, False),
         Rung("horizon_20", True, 20, False),
         Rung("converged", True, 20, True))
NAMES = tuple(r.name for r in RUNGS)

# the columns of a ladder's table, beside the scene and the rung
COLUMNS = ("rms_tracking_error_m", "max_tracking_error_m", "min_clearance_m", "collision_steps",
           "capture_time_s", "converged_fraction")


def rung_config(config: NMPCConfig, rung: Rung) -> NMPCConfig:
    """The controller's settings on this rung."""
    changes = {}
    if rung.horizon is not None:
        changes.update(Np=rung.horizon, Nc=rung.horizon)
    if rung.converged:
        changes.update(iterations=max(config.iterations, CONVERGED_ITERATIONS),
                       qp_iterations=max(config.qp_iterations, CONVERGED_QP_ITERATIONS))
    return config.replace(**changes)


def select(names) -> tuple[Rung, ...]:
    """The rungs of these names, in the ladder's order; ValueError naming an unknown one."""
    names = tuple(names)
    unknown = [n for n in names if n not in NAMES]
    if unknown or not names:
        raise ValueError(f"rungs: expected names among {NAMES}, got {list(names)}")
    return tuple(r for r in RUNGS if r.name in names)


def run(scenes: Scenario, config: NMPCConfig, rungs=RUNGS, *, length: int | None = None,
        progress: Callable[[str], None] | None = None, **kwargs) -> dict:
    """Every rung on a batch of scenes (leaves with a leading axis B), one compiled program per
    rung (`sweep.monte_carlo`); or, with `length`, on one scene padded to `length` steps in the
    program that scenes of either mode and of up to `length` steps share (`sweep.sweep`).

    Returns:
      {rung name: (Trace with a leading axis B (1 with `length`), Timing, the rung's config)}.
    """
    out = {}
    for rung in rungs:
        cfg = rung_config(config, rung)
        if length is None:
            trace, timing = sweep.monte_carlo(scenes, cfg, oracle=rung.oracle, **kwargs)
        else:
            trace, timing = sweep.sweep(scenes, cfg, {"Q": np.array([float(cfg.Q)])},
                                        length=length, oracle=rung.oracle, **kwargs)
        if progress:
            progress(f"{rung.name} (Np={cfg.Np}, Nc={cfg.Nc}, {cfg.iterations} iterations): "
                     f"compiled in {timing.compile_s:.1f} s, ran in {timing.run_s:.1f} s")
        out[rung.name] = (trace, timing, cfg)
    return out


def rung_rows(ladder: Mapping, mode: str, T: float, transient: float, scene_names=None
              ) -> list[dict]:
    """One row per (scene, rung) of `run`'s result: the rung, its horizons, the `COLUMNS`
    metrics (`metrics.summary`) and the run's milliseconds per closed-loop scenario-step."""
    rows = []
    for name, (trace, timing, cfg) in ladder.items():
        per_step_ms = 1e3 * timing.run_s / (timing.batch * trace.t.shape[1])
        for i, r in enumerate(sweep.metric_rows(trace, cfg, mode, transient=transient, T=T)):
            rows.append({"scene": i if scene_names is None else scene_names[i], "rung": name,
                         "Np": cfg.Np, "Nc": cfg.Nc, "iterations": cfg.iterations,
                         **{k: r.get(k) for k in COLUMNS}, "ms_per_step": per_step_ms})
    return rows


def _median(values) -> float | None:
    v = np.array([x for x in values if x is not None], float)
    return float(np.median(v)) if v.size else None


def summary(rows: list[dict], reference: str = "true_positions") -> dict:
    """Per rung: the median over scenes of RMS tracking, of minimum clearance, and of each
    scene's RMS over the reference rung's (the controller's RMS over oracle (a)'s)."""
    by = {}
    for r in rows:
        by.setdefault(r["rung"], {})[r["scene"]] = r
    ref = by.get(reference, {})
    out = {}
    for name, scenes in by.items():
        ratios = [s["rms_tracking_error_m"] / ref[k]["rms_tracking_error_m"]
                  for k, s in scenes.items()
                  if k in ref and s["rms_tracking_error_m"] is not None
                  and ref[k]["rms_tracking_error_m"]]
        clearances = [s["min_clearance_m"] for s in scenes.values()
                      if s["min_clearance_m"] is not None]
        out[name] = {"scenes": len(scenes),
                     "median_rms_tracking_m": _median(s["rms_tracking_error_m"]
                                                      for s in scenes.values()),
                     "median_min_clearance_m": _median(clearances),
                     "min_clearance_m": min(clearances, default=None),
                     "collisions": sum(s["collision_steps"] > 0 for s in scenes.values()),
                     f"median_rms_over_{reference}": _median(ratios)}
    return out
