"""Sweeps and Monte-Carlo batches (jaxnmpc/sweep.py) against single runs of the same closed loop,
on one device and split across four; the grid's validation and its table."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CLEAN,
    LOOP_CONFIG,
    LOOP_PREDICTOR,
    P,
    finite_or_null,
    line_scene,
    simulate,
    strict,
    synthetic_trace,
)

from jaxnmpc import nmpc, sweep
from jaxnmpc.nmpc import NMPCConfig


@pytest.fixture(scope="module")
def sim():
    return simulate


OFFSETS = (0.15, -0.15, 0.25, 0.3, -0.25)  # five: not a multiple of four devices
GRID = sweep.grid(Q=[0.5, 2.0, 4.0, 6.0, 8.0], R=[0.2])  # the same axes, so the same program
KEY = jax.random.PRNGKey(1)


def five_scenes():
    """Scenes off the line. (A sphere exactly on it is a bifurcation, pass left or right, where
    batched and single runs may round differently and then rightly choose different sides.)"""
    scenes = [line_scene(offset) for offset in OFFSETS]
    return scenes, jax.tree.map(lambda *x: jnp.stack(x), *scenes)


def batched_runs(devices=None):
    """A Monte-Carlo batch of the five scenes, then a five-point sweep of the first one."""
    _, batch = five_scenes()
    weights = {"Q": np.full(5, 1.0), "R": np.full(5, 0.05)}
    mc = sweep.monte_carlo(batch, LOOP_CONFIG, weights, params=P, key=KEY,
                           predictor_config=LOOP_PREDICTOR, devices=devices)
    swept = sweep.sweep(line_scene(OFFSETS[0]), LOOP_CONFIG, GRID, params=P, key=KEY,
                        predictor_config=LOOP_PREDICTOR, devices=devices)
    return mc, swept


@pytest.fixture(scope="module")
def batched():
    """A Monte-Carlo batch and a sweep of the line scenes (~1 minute under load: the one
    batched closed-loop program, which the vmap-equals-single checks need)."""
    return batched_runs()


def test_monte_carlo_batch_equals_single_runs(sim, batched):
    (traces, timing), _ = batched
    assert (timing.batch, timing.devices) == (5, 1) and timing.compile_s > 0
    for i, s in enumerate(five_scenes()[0]):
        single = sim(s, LOOP_CONFIG, KEY, CLEAN)
        np.testing.assert_allclose(traces.q[i], single.q, atol=1e-6)
        np.testing.assert_allclose(traces.clearance[i], single.clearance, atol=1e-6)


def test_sweep_points_equal_single_runs_and_reuse_the_executable(sim, batched):
    _, (traces, timing) = batched
    assert timing.compile_s == 0.0  # the Monte-Carlo batch compiled the same program
    for i in (0, 4):
        config = nmpc.NMPCConfig.paper(R=GRID["R"][i], Q=GRID["Q"][i], clearance_constraint=1.0,
                                       d_safe=0.02)
        single = sim(line_scene(OFFSETS[0]), config, KEY, CLEAN)
        np.testing.assert_allclose(traces.q[i], single.q, atol=1e-6)
    rows = sweep.metric_rows(traces, LOOP_CONFIG, "path", GRID)
    assert [r["Q"] for r in rows] == [0.5, 2.0, 4.0, 6.0, 8.0]
    assert all(np.isfinite(r["min_clearance_m"]) for r in rows)


SHARDED = """
import json, sys
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import test_sweep as t
assert len(jax.devices()) == 4, jax.devices()
(mc, tm), (swept, ts) = t.batched_runs()
print("RESULT" + json.dumps(dict(mc=np.asarray(mc.q).tolist(), sweep=np.asarray(swept.q).tolist(),
                                 devices=tm.devices, padded=tm.padded, batch=tm.batch,
                                 sweep_compile=ts.compile_s)))
"""


@pytest.mark.slow
def test_one_padded_program_serves_every_horizon(sim, batched):
    """(5, 2) and (3, 1) in one program padded to N_p = 5, N_c = 2 (`NMPCConfig.steps_used`,
    `moves_used`): each pair's run equals its own program's (the first sweep point's run from
    `batched`, and a single run at (3, 1)); `sweep.horizons` runs that program and gives each
    pair its own rows; a bad pair names the field. `-m slow`: two closed-loop compiles, 56 s
    alone and 124 s in the suite's load (by default the padded solve is checked against its
    own in tests/test_solver.py, and `sweep horizons` runs in tests/test_cli_short_runs.py)."""
    _, (traces, _) = batched
    point = {"Q": GRID["Q"][:1], "R": GRID["R"][:1]}
    scene = line_scene(OFFSETS[0])
    pairs = [(5, 2), (3, 1)]
    padded_points = {"Q": np.repeat(point["Q"], 2), "R": np.repeat(point["R"], 2),
                     "steps_used": np.array([5.0, 3.0]), "moves_used": np.array([2.0, 1.0])}
    both, _ = sweep.sweep(scene, LOOP_CONFIG, padded_points, params=P, key=KEY,
                          predictor_config=LOOP_PREDICTOR)
    short = LOOP_CONFIG.replace(Np=3, Nc=1, Q=GRID["Q"][0], R=GRID["R"][0])
    own = [jax.tree.map(lambda x: x[0], traces), sim(scene, short, KEY, CLEAN)]
    for i, single in enumerate(own):
        for field in ("q", "V", "clearance", "cost"):
            np.testing.assert_allclose(getattr(both, field)[i], getattr(single, field),
                                       rtol=0, atol=1e-8, err_msg=f"{pairs[i]} {field}")
        np.testing.assert_array_equal(both.iterations[i], single.iterations)
    rows = sweep.horizons(scene, LOOP_CONFIG, pairs, point, params=P, key=KEY,
                          predictor_config=LOOP_PREDICTOR)
    assert [(r["Np"], r["Nc"], r["shared_program"]) for r in rows] == [(5, 2, True),
                                                                       (3, 1, True)]
    assert rows[0]["compile_s"] == 0.0  # the program above
    for row, (Np, Nc), i in zip(rows, pairs, range(2), strict=True):
        want = sweep.metric_rows(jax.tree.map(lambda x, i=i: x[i:i + 1], both),
                                 LOOP_CONFIG.replace(Np=Np, Nc=Nc), "path", point)[0]
        assert row["min_clearance_m"] == want["min_clearance_m"]
    with pytest.raises(ValueError, match="NMPCConfig.Nc: must be <= Np"):
        sweep.horizons(scene, LOOP_CONFIG, [(2, 3)], point)


@pytest.mark.slow
def test_sharded_over_four_devices_equals_one_device(batched):
    """In a subprocess, since the device count is fixed when JAX starts: the batch axis split
    across 4 forced host devices, 5 instances padded to 8, gives the one-device results.
    `-m slow` (a subprocess compiling the closed loop twice more, ~45 s)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SHARDED, os.path.dirname(__file__)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    out = json.loads(line[len("RESULT"):])
    assert (out["devices"], out["padded"], out["batch"]) == (4, 8, 5)
    assert out["sweep_compile"] == 0.0
    (mc, _), (swept, _) = batched
    # each forced CPU device loops over its rows instead of vmapping (docs/scaling.md): the
    # same arithmetic up to the rounding of vectorised code, as in the vmap test above
    np.testing.assert_allclose(np.array(out["mc"]), mc.q, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.array(out["sweep"]), swept.q, rtol=0, atol=1e-6)


def test_bad_grid_names_the_axis():
    with pytest.raises(ValueError, match="unknown axis 'q'"):
        sweep.check_grid({"q": np.ones(2)})
    with pytest.raises(ValueError, match="grid.mass_scale"):
        sweep.check_grid({"mass_scale": np.array([1.0, -1.0])})
    with pytest.raises(ValueError, match="lengths"):
        sweep.check_grid({"Q": np.ones(2), "R": np.ones(3)})
    with pytest.raises(ValueError, match=r"grid\.T: cannot be swept"):
        sweep.check_grid({"T": np.array([0.25, 0.5])})
    # a padded horizon beyond the static one, or half of the pair: named before any compile
    for bad in ({"steps_used": np.array([3.0, 6.0]), "moves_used": np.array([1.0, 1.0])},
                {"steps_used": np.array([3.0])}):
        with pytest.raises(ValueError, match="NMPCConfig.steps_used"):
            sweep.sweep(line_scene(0.0), LOOP_CONFIG, bad)


def test_sweep_table_of_short_traces_is_strict(tmp_path):
    traces = jax.tree.map(lambda *x: np.stack(x), synthetic_trace(1), synthetic_trace(1))
    points = {"Q": np.array([1.0, 2.0])}
    rows = sweep.metric_rows(traces, NMPCConfig.soft_only(), "path", points, T=0.5)
    assert [r["Q"] for r in rows] == [1.0, 2.0]
    assert all(r["rms_tracking_error_m"] is None and r["transient_s"] == 10.0 for r in rows)
    sweep.write_table(rows, tmp_path / "t", {"steps": 1})
    finite_or_null(strict((tmp_path / "t.json").read_text()))
    assert sweep.pareto_front(np.array([np.nan, 1.0, 2.0]), np.array([5.0, 1.0, 2.0])).tolist() \
        == [1, 2]  # a point without a tracking error is on no front
