"""Runs shorter than a metric's window: metrics are None (null), never NaN; output files are
strict JSON with the user's permissions; every command at its shortest durations either
succeeds with finite-or-null figures or refuses the duration in one line (docs/metrics.md)."""

import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnmpc import _io, cli, paper
from jaxnmpc import closed_loop as cl
from jaxnmpc.nmpc import NMPCConfig

CONFIG = NMPCConfig.soft_only()
WINDOWED = ("rms_tracking_error_m", "max_tracking_error_m", "max_nn_horizon_error_after_k40_m",
            "capture_time_s", "rms_distance_after_capture_m")


def strict(text: str):
    """json.loads that refuses NaN and +-Infinity (which Python's json accepts by default)."""
    def refuse(name):
        raise ValueError(f"non-finite JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def finite_or_null(tree, where="") -> None:
    if isinstance(tree, dict):
        for k, v in tree.items():
            finite_or_null(v, f"{where}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            finite_or_null(v, f"{where}[{i}]")
    elif isinstance(tree, float):
        assert math.isfinite(tree), where


def synthetic(K, T=0.5, S=1, Np=5, dp=None, horizon_error=None):
    """A Trace of K sampling instants with known values (no simulation)."""
    r = np.random.default_rng(K)
    t = np.arange(K) * T
    dp = r.uniform(0.01, 0.3, K) if dp is None else np.asarray(dp, float)
    h = r.uniform(0.0, 0.05, (K, S + 1)) if horizon_error is None else horizon_error
    fields = dict(
        t=t, q=r.normal(size=(K, 4)), qd=r.normal(size=(K, 4)) * 0.1,
        V=r.uniform(-20, 20, (K, 4)), tip=r.normal(size=(K, 3)), desired=r.normal(size=(K, 3)),
        spheres=r.normal(size=(K, S, 3)), predicted_spheres=r.normal(size=(K, S, Np, 3)),
        predicted_target=r.normal(size=(K, Np, 3)), clearance=r.uniform(0.01, 0.2, K), dp=dp,
        horizon_error=h, one_step_error=h, manipulability=r.uniform(0.01, 0.1, K),
        cost=r.uniform(size=K), violation=r.uniform(0, 1e-4, K),
        iterations=np.full(K, 3), converged=np.ones(K, bool), fallback=np.zeros(K, bool),
        skipped=np.zeros((K, S + 1), int), rejected=np.zeros((K, S + 1), int))
    return cl.Trace(**fields)


# --- metrics of short traces ------------------------------------------------------------------

@pytest.mark.parametrize("K", [1, 2, 20])  # 0.5 s, 1 s, 10 s: every window empty
@pytest.mark.parametrize("mode", ["path", "target"])
def test_every_empty_window_is_none(K, mode):
    m = cl.metrics(synthetic(K), CONFIG, mode, T=0.5)
    for key in WINDOWED[:3] + (WINDOWED[3:] if mode == "target" else ()):
        assert m[key] is None, key
    assert m["transient_s"] == 10.0 and m["horizon_error_from_step"] == 41
    assert m["duration_s"] == pytest.approx(0.5 * K)
    finite_or_null(strict(json.dumps(m, allow_nan=False)))
    assert m["min_clearance_m"] is not None and m["nonfinite_steps"] == 0


def test_one_instant_needs_the_sampling_period():
    with pytest.raises(ValueError, match="T"):
        cl.metrics(synthetic(1), CONFIG, "path")


def test_windows_that_exist_match_a_direct_computation():
    K, T = 50, 0.5  # 25 s: the transient (t >= 10 s) and k >= 41 are reached
    tr = synthetic(K, T)
    m = cl.metrics(tr, CONFIG, "path")
    after = np.asarray(tr.dp)[20:]  # t = 10.0, 10.5, ...
    assert m["rms_tracking_error_m"] == pytest.approx(np.sqrt(np.sum(after**2) / after.size))
    assert m["max_tracking_error_m"] == pytest.approx(after.max())
    # path mode: the spheres' column only, from k = 41
    assert m["max_nn_horizon_error_after_k40_m"] == pytest.approx(
        np.asarray(tr.horizon_error)[41:, 0].max())


def test_capture_time_and_after_capture():
    T, K = 0.5, 40
    dp = np.full(K, 0.1)
    dp[10:] = 0.01  # inside 2 cm from t = 5 s to the end (15 s > the 5 s hold)
    m = cl.metrics(synthetic(K, T, dp=dp), CONFIG, "target")
    assert m["capture_time_s"] == pytest.approx(5.0)
    assert m["rms_distance_after_capture_m"] == pytest.approx(0.01)
    dp[18:] = 0.1  # leaves at 9 s, inside for 4 s: less than the hold, never captured
    m = cl.metrics(synthetic(K, T, dp=dp), CONFIG, "target")
    assert m["capture_time_s"] is None and m["rms_distance_after_capture_m"] is None
    assert m["capture_hold_s"] == 5.0 and m["capture_radius_m"] == 0.02


def test_nonfinite_values_are_none_and_counted():
    dp = np.full(30, 0.05)
    dp[25] = np.nan
    m = cl.metrics(synthetic(30, dp=dp), CONFIG, "path")
    assert m["rms_tracking_error_m"] is None and m["nonfinite_steps"] == 1
    assert m["final_tracking_error_m"] == pytest.approx(0.05)
    strict(json.dumps(m, allow_nan=False))


def test_sweep_table_of_short_traces_is_strict(tmp_path):
    import jax

    from jaxnmpc import sweep as sw

    traces = jax.tree.map(lambda *x: np.stack(x), synthetic(1), synthetic(1))
    points = {"Q": np.array([1.0, 2.0])}
    rows = sw.table(traces, CONFIG, "path", points, T=0.5)
    assert [r["Q"] for r in rows] == [1.0, 2.0]
    assert all(r["rms_tracking_error_m"] is None and r["transient_s"] == 10.0 for r in rows)
    sw.write_table(rows, tmp_path / "t", {"steps": 1})
    finite_or_null(strict((tmp_path / "t.json").read_text()))
    assert sw.pareto_front(np.array([np.nan, 1.0, 2.0]), np.array([5.0, 1.0, 2.0])).tolist() \
        == [1, 2]  # a point without a tracking error is on no front


# --- file output ------------------------------------------------------------------------------

def test_json_writer_refuses_nan_and_infinity(tmp_path):
    for bad in (float("nan"), float("inf"), np.float32("nan"), [1.0, -np.inf]):
        with pytest.raises(ValueError, match="not JSON compliant"):
            _io.write_json(tmp_path / "x.json", {"a": bad})
        assert not (tmp_path / "x.json").exists()
    assert not list(tmp_path.iterdir())  # no temporary file left behind


def test_csv_none_is_an_empty_cell(tmp_path):
    _io.write_csv(tmp_path / "t.csv", [{"a": 1.5, "b": None}, {"a": None, "b": 2}])
    assert (tmp_path / "t.csv").read_text().splitlines() == ["a,b", "1.5,", ",2"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_files_get_the_users_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        _io.write_json(tmp_path / "a.json", {"x": 1})
        _io.write_csv(tmp_path / "a.csv", [{"x": 1}])
        (tmp_path / "ref").write_text("")  # what open() gives any file of this user
    finally:
        os.umask(old)
    want = (tmp_path / "ref").stat().st_mode & 0o777
    assert want == 0o666 & ~umask
    for name in ("a.json", "a.csv"):
        assert (tmp_path / name).stat().st_mode & 0o777 == want, name


# --- every command at its shortest durations ---------------------------------------------------

TOO_SHORT = [["simulate", "--duration", "0.4"], ["sweep", "weights", "--duration", "0.2"],
             ["sweep", "horizons", "--duration", "0.49"], ["monte-carlo", "--duration", "0.1"],
             ["sensitivity", "--duration", "0.3"], ["tune", "--duration", "0.25"],
             ["paper", "--duration-rectangle", "0.4"], ["paper", "--duration-target", "0"],
             ["predictor", "--steps", "0"]]


@pytest.mark.parametrize("argv", TOO_SHORT, ids=lambda a: "-".join(a[:-1]))
def test_a_run_with_no_step_is_refused_in_one_line(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--out", str(tmp_path)])
    assert e.value.code == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and argv[-2] in err and "Traceback" not in err
    assert out == "" and not list(tmp_path.iterdir())  # refused before computing anything


@pytest.fixture(scope="module")
def quick_solver():
    """The NMPC solve replaced by one that keeps its warm start, so that each command compiles
    in seconds: these tests are about windows, files and figures of short runs, not about the
    solve (the real solve's short run: test_cli.py). Every compiled-program cache is emptied on
    both sides, so no program of the stand-in outlives this module."""
    import jax

    from jaxnmpc import batching, nmpc

    def clear():
        jax.clear_caches()
        batching._EXECUTABLES.clear()
        paper.clear_compiled()

    mp = pytest.MonkeyPatch()
    clear()
    mp.setattr(nmpc, "solve", lambda config, params, x0, desired, obstacles, warm: warm)
    yield
    mp.undo()
    clear()


def run_cli(argv, out) -> None:
    assert cli.main([*argv, "--out", str(out)]) == 0


def written(out) -> dict:
    """Every JSON file under `out`, strictly parsed, each checked finite or null."""
    files = {p.name: strict(p.read_text()) for p in out.glob("*.json")}
    for name, data in files.items():
        finite_or_null(data, name)
    return files


# The rectangle's simulate (real solver, 12 steps) is in test_cli.py. sensitivity takes the
# tuning objective so that tune, on one scene, reuses its two compiled programs.
SHORTEST = {
    "sweep-weights": ["sweep", "weights", "--Q", "0.5,2", "--R", "0.05", "--duration", "0.5"],
    "sweep-horizons": ["sweep", "horizons", "--pairs", "3:2", "--duration", "0.5"],
    "monte-carlo": ["monte-carlo", "--scenes", "2", "--duration", "0.5"],
    "sensitivity": ["sensitivity", "--objective", "safe_tracking", "--duration", "0.5"],
    "tune": ["tune", "--train", "1", "--held-out", "1", "--steps", "1", "--duration", "0.5"],
}


@pytest.mark.parametrize("name", SHORTEST)
def test_shortest_run_of_each_command(name, quick_solver, tmp_path, capsys):
    run_cli(SHORTEST[name], tmp_path)
    printed = capsys.readouterr().out
    assert "nan" not in printed.lower().replace("n/a", "")
    files = written(tmp_path)
    assert files and all(p.stat().st_size > 0 for p in tmp_path.glob("*.png"))
    if name.startswith("sweep"):
        table = next(iter(files.values()))
        assert all(r["rms_tracking_error_m"] is None for r in table["rows"])
        csv = next(tmp_path.glob("*.csv")).read_text().splitlines()
        assert len(csv) == 1 + len(table["rows"]) and "nan" not in "".join(csv).lower()
    if name == "monte-carlo":
        meta = files["monte_carlo.json"]["meta"]
        assert meta["rms_tracking_m"] == {"scenes": 0, "median": None, "p95": None, "max": None}
        assert meta["transient_s"] == 5.0
        assert (tmp_path / "monte_carlo_tracking.png").stat().st_size > 0


@pytest.mark.parametrize("steps", ["1", "42"])  # the shortest; the first with k >= 41
def test_predictor_at_its_shortest(steps, tmp_path, capsys):
    run_cli(["predictor", "--steps", steps], tmp_path)
    rows = written(tmp_path)["predictor.json"]["obstacle_eq9"]
    for r in rows.values():
        assert r["horizon_error_from_step"] == 41
        assert (r["max_horizon_error_after_k40_m"] is None) == (steps != "42")
    assert ("n/a (no sample at k >= 41)" in capsys.readouterr().out) == (steps != "42")


@settings(max_examples=6, deadline=None)
@given(Q=st.lists(st.floats(0.0, 50.0), min_size=2, max_size=2),
       R=st.floats(0.0, 5.0), duration=st.floats(0.5, 0.7))
def test_sweep_flags_property(quick_solver, tmp_path_factory, Q, R, duration):
    """Any weights and any duration of one step (one compiled shape: a 2 x 1 grid, 1 step)."""
    out = tmp_path_factory.mktemp("sweep")
    run_cli(["sweep", "weights", "--Q", ",".join(map(repr, Q)), "--R", repr(R),
             "--duration", repr(duration)], out)
    rows = written(out)["sweep_weights.json"]["rows"]
    assert [r["Q"] for r in rows] == pytest.approx(Q)


def test_paper_runs_the_paper_preset(quick_solver, tmp_path, capsys):
    """`jaxnmpc paper` runs NMPCConfig.paper() and records its settings; its two scenes, of
    both modes and different lengths, share one compiled closed loop."""
    run_cli(["paper", "--duration-rectangle", "1.0", "--duration-target", "0.5",
             "--predictor-steps", "1"], tmp_path)
    printed = capsys.readouterr().out
    # the target scene at its shortest (the rectangle's shortest simulate: test_cli.py)
    m = written(tmp_path)["moving_target_metrics.json"]
    assert m["rms_tracking_error_m"] is None and m["transient_s"] == 10.0
    assert m["max_nn_horizon_error_after_k40_m"] is None and m["horizon_error_from_step"] == 41
    assert m["capture_time_s"] is None and "n/a (not captured)" in printed
    assert "n/a (no sample at t >= 10 s)" in printed
    assert (tmp_path / "moving_target.gif").stat().st_size > 0
    assert printed.count("compiling the closed loop") == 1
    assert "[moving_target] the closed loop (1 of 2 steps) is already compiled" in printed
    experiments = written(tmp_path)["metrics.json"]["experiments"]
    assert experiments["moving_target"]["compile_s"] == 0.0
    assert experiments["moving_target"]["duration_s"] == 0.5  # its own steps, not the padding
    assert experiments["rectangle"]["duration_s"] == 1.0
    assert "capture_time_s" in experiments["moving_target"]
    settings = written(tmp_path)["metrics.json"]["settings"]
    assert settings == {**paper.settings(NMPCConfig.paper()), "window": 100}
    assert settings["clearance_constraint"] == 1.0
    assert NMPCConfig.soft_only().clearance_constraint == 0.0
