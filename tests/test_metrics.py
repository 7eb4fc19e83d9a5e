"""The closed-loop figures of merit (jaxnmpc/metrics.py) on synthetic traces: windows a short run
does not reach are None (null), never NaN; those it reaches match a direct computation."""

import json

import numpy as np
import pytest
from helpers import finite_or_null, strict
from helpers import synthetic_trace as synthetic

from jaxnmpc import metrics
from jaxnmpc.nmpc import NMPCConfig

CONFIG = NMPCConfig.soft_only()
WINDOWED = ("rms_tracking_error_m", "max_tracking_error_m", "max_nn_horizon_error_after_k40_m",
            "capture_time_s", "rms_distance_after_capture_m")


@pytest.mark.parametrize("K", [1, 2, 20])  # 0.5 s, 1 s, 10 s: every window empty
@pytest.mark.parametrize("mode", ["path", "target"])
def test_every_empty_window_is_none(K, mode):
    m = metrics.summary(synthetic(K), CONFIG, mode, T=0.5)
    for key in WINDOWED[:3] + (WINDOWED[3:] if mode == "target" else ()):
        assert m[key] is None, key
    assert m["transient_s"] == 10.0 and m["horizon_error_from_step"] == 41
    assert m["duration_s"] == pytest.approx(0.5 * K)
    finite_or_null(strict(json.dumps(m, allow_nan=False)))
    assert m["min_clearance_m"] is not None and m["nonfinite_steps"] == 0


def test_one_instant_needs_the_sampling_period():
    with pytest.raises(ValueError, match="T"):
        metrics.summary(synthetic(1), CONFIG, "path")


def test_windows_that_exist_match_a_direct_computation():
    K, T = 50, 0.5  # 25 s: the transient (t >= 10 s) and k >= 41 are reached
    tr = synthetic(K, T)
    m = metrics.summary(tr, CONFIG, "path")
    after = np.asarray(tr.tracking_error)[20:]  # t = 10.0, 10.5, ...
    assert m["rms_tracking_error_m"] == pytest.approx(np.sqrt(np.sum(after**2) / after.size))
    assert m["max_tracking_error_m"] == pytest.approx(after.max())
    # path mode: the spheres' column only, from k = 41
    assert m["max_nn_horizon_error_after_k40_m"] == pytest.approx(
        np.asarray(tr.horizon_error)[41:, 0].max())


def test_capture_time_and_after_capture():
    T, K = 0.5, 40
    dp = np.full(K, 0.1)
    dp[10:] = 0.01  # inside 2 cm from t = 5 s to the end (15 s > the 5 s hold)
    m = metrics.summary(synthetic(K, T, dp=dp), CONFIG, "target")
    assert m["capture_time_s"] == pytest.approx(5.0)
    assert m["rms_distance_after_capture_m"] == pytest.approx(0.01)
    dp[18:] = 0.1  # leaves at 9 s, inside for 4 s: less than the hold, never captured
    m = metrics.summary(synthetic(K, T, dp=dp), CONFIG, "target")
    assert m["capture_time_s"] is None and m["rms_distance_after_capture_m"] is None
    assert m["capture_hold_s"] == 5.0 and m["capture_radius_m"] == 0.02


def test_nonfinite_values_are_none_and_counted():
    dp = np.full(30, 0.05)
    dp[25] = np.nan
    m = metrics.summary(synthetic(30, dp=dp), CONFIG, "path")
    assert m["rms_tracking_error_m"] is None and m["nonfinite_steps"] == 1
    assert m["final_tracking_error_m"] == pytest.approx(0.05)
    strict(json.dumps(m, allow_nan=False))


def test_unsafe_steps_and_the_solve_statuses_are_counted():
    """An applied plan more than 1 mm inside its own bound while the shifted plan was not is
    unsafe; one whose shifted plan was as bad is not; the statuses are counted apart."""
    from jaxnmpc import solver

    tr = synthetic(6)
    tr = tr._replace(violation=np.array([0.0, 2e-3, 2e-3, 5e-4, 0.0, 0.0]),
                     warm_violation=np.array([0.0, 0.0, 3e-3, 0.0, 0.0, 0.0]),
                     status=np.array([solver.CONVERGED, solver.RUNNING, solver.SHIFTED,
                                      solver.STALLED, solver.SHIFTED, solver.CONVERGED]))
    m = metrics.summary(tr, CONFIG, "path", T=0.5)
    assert m["unsafe_steps"] == 1
    assert (m["unconverged_steps"], m["shifted_steps"], m["stalled_steps"]) == (1, 2, 1)
    assert m["converged_fraction"] == pytest.approx(2 / 6)
