"""The closed-loop figures of merit of one run's `closed_loop.Trace`, as plain floats that
serialise as strict JSON. Definitions: docs/metrics.md.
"""

from __future__ import annotations

import numpy as np

from jaxnmpc import solver
from jaxnmpc.closed_loop import Trace
from jaxnmpc.nmpc import NMPCConfig

__all__ = ["CAPTURE_HOLD", "CAPTURE_RADIUS", "capture_time", "finite_or_none",
           "HORIZON_ERROR_FROM_STEP", "margin_misses", "summary", "unsafe_steps",
           "UNSAFE_VIOLATION"]

CAPTURE_RADIUS = 0.02  # [m]
CAPTURE_HOLD = 5.0  # [s]
HORIZON_ERROR_FROM_STEP = 41  # the predictors' error is judged after k = 40 (the paper's Fig. 8)
# a plan applied with a predicted violation above this (m or rad/s) while the shifted previous
# plan's was not counts as unsafe (`unsafe_steps`)
UNSAFE_VIOLATION = 1e-3


def _period(t: np.ndarray, T) -> float:
    """The sampling period: given, or read off the first two instants of the trace."""
    if T is not None:
        return float(T)
    if t.shape[0] < 2:
        raise ValueError("T: a trace of one sampling instant needs the sampling period T")
    return float(t[1] - t[0])


def finite_or_none(x) -> float | None:
    """A float, or None where it is not finite (a run that produced non-finite values)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _finite_list(x) -> list:
    return [finite_or_none(v) for v in np.ravel(x)]


def _rms(x):
    return np.sqrt(np.mean(x**2))


def _over(window: np.ndarray, x: np.ndarray, reduce) -> float | None:
    """reduce(x[window]); None for an empty window (a run that does not reach it)."""
    return finite_or_none(reduce(x[window])) if window.any() else None


def unsafe_steps(trace: Trace, margin: float = UNSAFE_VIOLATION) -> int:
    """The instants whose applied plan broke its own predicted constraints by more than `margin`
    while the shifted previous plan did not: a solve should have kept that plan instead."""
    applied, shifted = np.asarray(trace.violation), np.asarray(trace.warm_violation)
    return int(np.sum((applied > margin) & (shifted <= margin)))


def margin_misses(trace: Trace, sphere_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """How often the prediction margin failed to cover the predictor's error, per lead time.

    The forecast of sphere s made at sample k for k + j is covered when its realised error
    |predicted - true| is at most the margin it was grown by (`Trace.margin`). The forecasts
    made once a lead-j error has been scored count (k >= j + 1: before that the bound has no
    data and is nil, a calibration period of N_p + 1 samples at most), those whose truth the
    run reaches, of the slots in `sphere_mask` (S,), or (B, S) for a batch (default: all).

    Args:
      trace: one run's Trace, or a batch of them (leading axes before K).

    Returns:
      (misses (Np,), forecasts (Np,)) counts: misses / forecasts is the empirical miscoverage.
    """
    pred, truth = np.asarray(trace.predicted_spheres), np.asarray(trace.spheres)
    margin = np.asarray(trace.margin)
    K, S, Np = pred.shape[-4:-1]
    pred, truth = pred.reshape(-1, K, S, Np, 3), truth.reshape(-1, K, S, 3)
    margin = margin.reshape(-1, K, S, Np)
    B = pred.shape[0]
    live = np.ones(S, bool) if sphere_mask is None else np.asarray(sphere_mask, bool)
    live = np.broadcast_to(live.reshape(-1, 1, S), (B, 1, S))  # (S,) or one row per run
    misses, counts = np.zeros(Np, int), np.zeros(Np, int)
    for j in range(1, Np + 1):
        first = j + 1  # the first forecast made after a lead-j error was scored
        err = np.linalg.norm(pred[:, first: K - j, :, j - 1] - truth[:, first + j:], axis=-1)
        counted = np.broadcast_to(live, err.shape)
        misses[j - 1] = int(np.sum(counted & ~(err <= margin[:, first: K - j, :, j - 1])))
        counts[j - 1] = int(np.sum(counted))
    return misses, counts


def capture_time(trace: Trace, radius=CAPTURE_RADIUS, hold=CAPTURE_HOLD,
                 T: float | None = None) -> float | None:
    """First t with D_p <= radius after which D_p stays <= radius for `hold` s; None if that
    never happens within the run (a run shorter than `hold` included)."""
    dp, t = np.asarray(trace.tracking_error), np.asarray(trace.t)
    n_hold = int(round(hold / _period(t, T)))
    inside = dp <= radius  # False where dp is NaN
    for k in range(len(dp) - n_hold):
        if inside[k: k + n_hold + 1].all():
            return float(t[k])
    return None


def summary(trace: Trace, config: NMPCConfig, mode: str, transient: float = 10.0,
            wall: dict | None = None, T: float | None = None) -> dict:
    """The closed-loop figures of merit as plain floats (docs/metrics.md).

    A figure over a window the run does not reach (after the transient, after k = 40, after
    capture) is None, and the window is recorded beside it; so is any figure that comes out
    non-finite (`nonfinite_steps` counts the instants with a non-finite value). Nothing
    returned is NaN, so it serialises as strict JSON.

    Args:
      trace: one run's Trace, leading axis K >= 1.
      config: the controller (its bounds).
      mode: "path" or "target".
      transient: [s] excluded from the tracking errors.
      wall: timings to add.
      T: sampling period [s] (default: read off trace.t, K >= 2).
    """
    t = np.asarray(trace.t)
    T = _period(t, T)
    dp = np.asarray(trace.tracking_error)
    clear = np.asarray(trace.clearance)
    after = t >= transient
    checked = [dp, clear, trace.qd, trace.V, trace.manipulability, trace.horizon_error,
               trace.violation]
    finite = np.all(np.stack([np.all(np.isfinite(np.reshape(x, (t.shape[0], -1))), axis=1)
                              for x in checked]), axis=0)
    out = {
        "duration_s": float(t[-1] + T),
        "transient_s": float(transient),
        "rms_tracking_error_m": _over(after, dp, _rms),
        "max_tracking_error_m": _over(after, dp, np.max),
        "final_tracking_error_m": finite_or_none(dp[-1]),
        "initial_tracking_error_m": finite_or_none(dp[0]),
        "min_clearance_m": finite_or_none(np.min(clear)),
        "collision_steps": int(np.sum(clear <= 0)),
        "max_joint_speed_rad_s": _finite_list(np.max(np.abs(trace.qd), axis=0)),
        "joint_speed_bound_rad_s": np.asarray(config.qd_max).tolist(),
        "max_voltage_V": _finite_list(np.max(np.abs(trace.V), axis=0)),
        "voltage_bound_V": np.asarray(config.v_max).tolist(),
        "min_manipulability": finite_or_none(np.min(trace.manipulability)),
        "fallback_steps": int(np.sum(trace.fallback)),
        "converged_fraction": float(np.mean(trace.converged)),
        "unconverged_steps": int(np.sum(np.asarray(trace.status) == solver.RUNNING)),
        "infeasible_steps": int(np.sum(np.asarray(trace.status) == solver.INFEASIBLE)),
        "stalled_steps": int(np.sum(np.asarray(trace.status) == solver.STALLED)),
        "shifted_steps": int(np.sum(np.asarray(trace.status) == solver.SHIFTED)),
        "unsafe_steps": unsafe_steps(trace),
        "mean_iterations": float(np.mean(trace.iterations)),
        "max_predicted_violation": finite_or_none(np.max(trace.violation)),
        "nonfinite_steps": int(np.sum(~finite)),
    }
    # the objects a predictor serves: the spheres, and the target when it is predicted
    h = np.asarray(trace.horizon_error)
    late = np.arange(t.shape[0]) >= HORIZON_ERROR_FROM_STEP
    h = h[late][:, : h.shape[1] - (mode != "target")]
    out["horizon_error_from_step"] = HORIZON_ERROR_FROM_STEP
    out["max_nn_horizon_error_after_k40_m"] = finite_or_none(np.max(h)) if h.size else None
    if mode == "target":
        tc = capture_time(trace, T=T)
        out["capture_radius_m"], out["capture_hold_s"] = CAPTURE_RADIUS, CAPTURE_HOLD
        out["capture_time_s"] = tc
        post = t >= tc if tc is not None else np.zeros_like(t, bool)
        out["rms_distance_after_capture_m"] = _over(post, dp, _rms)
    if wall:
        out.update(wall)
    return out
