"""The oracle ladder (jaxnmpc/oracle.py, `jaxnmpc oracle`): every rung end to end on the line
past a sphere, the truth reaching the solve, and the true-position rungs holding the bound.

One batched run of the true-position rung serves every test but two marked `-m slow`: the
whole command (one rung more, for the paper scenes) and the other rungs (four programs of
~40 s each, which differ from true_positions in the predictor and in the static numbers
`rung_config` sets; the controller rung is the closed loop that test_sweep.py and
test_closed_loop.py test)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import LOOP_CONFIG, LOOP_PREDICTOR, P, finite, line_scene, stack

from jaxnmpc import cli, oracle, plotting, scenarios

CONFIG = LOOP_CONFIG
OFFSETS = (0.0, 0.03, 0.15, -0.15)  # the sphere on the line first, then above or below


def sinking_scene():
    """The line with the sphere sinking onto it from 25 cm above (a motion to predict)."""
    scene = line_scene(0.25)
    t = scenarios.sample_times(scene.obstacles.spheres.center.shape[0], scene.T,
                               scene.obstacles.spheres.center.dtype)
    drop = jnp.asarray(t)[:, None] * jnp.array([[0.0, 0.0, -0.02]])
    return scene.replace(obstacles=scene.obstacles.moved(scene.obstacles.spheres.center
                                                         + drop[:, None, :]))


SCENES = stack([line_scene(offset) for offset in OFFSETS] + [sinking_scene()])
NAMES = [f"offset {o}" for o in OFFSETS] + ["sinking"]
WEIGHTS = {"Q": np.full(5, 1.0), "R": np.full(5, 0.05)}  # test_sweep.py's batch: its program


SHORT = oracle.select(["true_positions"])
LONG = oracle.select(["controller", "horizon_10", "horizon_20", "converged"])


def run(rungs):
    return oracle.run(SCENES, CONFIG, rungs, points=WEIGHTS, params=P,
                      predictor_config=LOOP_PREDICTOR)


@pytest.fixture(scope="module")
def ladder():
    """The true-position rung on the five line scenes (~45 s under load: its batched closed
    loop, the only program of this file's default run)."""
    return run(SHORT)


def test_rung_configs_and_names():
    by = {r.name: oracle.rung_config(CONFIG, r) for r in oracle.RUNGS}
    assert (by["controller"].Np, by["controller"].Nc, by["controller"].iterations) == (5, 2, 20)
    assert (by["horizon_10"].Np, by["horizon_10"].Nc) == (10, 10)
    assert (by["converged"].Np, by["converged"].iterations) == (20, oracle.CONVERGED_ITERATIONS)
    assert float(by["converged"].T) == float(CONFIG.T)  # same sampling period on every rung
    assert [r.name for r in oracle.select(["converged", "controller"])] == ["controller",
                                                                           "converged"]
    with pytest.raises(ValueError, match="rungs"):
        oracle.select(["controller", "perfect"])


def check_runs(ladder):
    """Every rung finite, never fallen back, and the solve given the truth on an oracle rung."""
    for name, (trace, timing, cfg) in ladder.items():
        assert finite(trace), name
        assert trace.t.shape[:2] == (5, SCENES.steps) and timing.batch == 5
        assert not np.any(trace.fallback), name
        # what the solve saw: the predictions, or on an oracle rung the true future centres
        k = np.arange(SCENES.steps)[:, None] + 1 + np.arange(cfg.Np)[None, :]  # (K, Np)
        truth = np.asarray(SCENES.obstacles.spheres.center)[:, k]  # (5, K, Np, S, 3)
        seen = np.swapaxes(np.asarray(trace.predicted_spheres), 2, 3)  # (5, K, Np, S, 3)
        err = np.max(np.abs(seen - truth))
        if name == "controller":  # the predictor learns the sinking sphere's motion online
            assert err > 1e-3
        else:
            assert err == 0.0, name


def check_bound(ladder):
    """With the objects' future known, the true clearance at every sample is at least the
    bound d_safe, on the scene where the sphere sits on the line too (the bound binds there:
    the arm passes within 5 mm of it)."""
    d_safe = float(CONFIG.d_safe)
    for name, (trace, _, _) in ladder.items():
        clearance = np.asarray(trace.clearance)
        if name != "controller":
            assert clearance.min() >= d_safe - 1e-5, (name, clearance.min())
        assert clearance[0].min() <= d_safe + 5e-3, (name, clearance[0].min())


def test_every_rung_runs_and_the_truth_reaches_the_solve(ladder):
    assert list(ladder) == [r.name for r in SHORT]
    check_runs(ladder)


def test_true_positions_never_break_the_bound(ladder):
    check_bound(ladder)


@pytest.mark.slow
def test_long_horizon_rungs():
    ladder = run(LONG)
    check_runs(ladder)
    check_bound(ladder)


def test_table_and_summary(ladder):
    # a second rung made of the first with its errors doubled: the ratio is known
    trace, timing, cfg = ladder["true_positions"]
    doubled = trace._replace(tracking_error=2 * np.asarray(trace.tracking_error))
    runs = {**ladder, "controller": (doubled, timing, cfg)}
    rows = oracle.rung_rows(runs, "path", SCENES.T, 5.0, NAMES)
    assert len(rows) == len(NAMES) * 2
    assert {r["rung"] for r in rows} == {"true_positions", "controller"}
    s = oracle.summary(rows)
    for name in s:
        want = np.median([r["rms_tracking_error_m"] for r in rows if r["rung"] == name])
        assert s[name]["median_rms_tracking_m"] == pytest.approx(want)
    assert s["true_positions"]["median_rms_over_true_positions"] == pytest.approx(1.0)
    assert s["controller"]["median_rms_over_true_positions"] == pytest.approx(2.0)


def test_tip_paths_figure(ladder, tmp_path):
    traces = {name: trace.tip[0] for name, (trace, _, _) in ladder.items()}
    plotting.tip_paths(tmp_path / "paths.png", line_scene(), traces, "line")
    assert (tmp_path / "paths.png").stat().st_size > 0


def test_oracle_command_rejects_bad_input(tmp_path, capsys):
    assert cli.main(["oracle", "--rungs", "perfect", "--out", str(tmp_path)]) == 2
    assert "--rungs: expected names among" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["oracle", "--scenes", "-1", "--out", str(tmp_path)])
    assert "--scenes" in capsys.readouterr().err


@pytest.mark.slow
def test_oracle_command(tmp_path):
    """The whole command on short paper scenes (one more compiled rung, ~50 s): `-m slow`."""
    code = cli.main(["oracle", "--scenes", "0", "--rungs", "true_positions",
                     "--duration-rectangle", "2", "--duration-target", "1.5", "--out",
                     str(tmp_path)])
    assert code == 0
    table = json.loads((tmp_path / "oracle.json").read_text())
    assert {(r["scene"], r["rung"]) for r in table["rows"]} == {
        ("rectangle", "true_positions"), ("moving_target", "true_positions")}
    assert set(table["meta"]["summary"]) == {"rectangle", "moving_target"}
    for name in ("rectangle", "moving_target"):
        assert (tmp_path / f"oracle_{name}.png").stat().st_size > 0
    assert cli.main(["oracle", "--rungs", "perfect", "--out", str(tmp_path)]) == 2

