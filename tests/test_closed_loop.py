"""Closed-loop runs: a detour around a sphere on the path, batched runs (sweeps and
Monte-Carlo batches) against single runs, measurement faults, determinism, no recompilation."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import closed_loop as cl
from jaxnmpc import nmpc, scenarios
from jaxnmpc import predictor as pr
from jaxnmpc import sweep as sw
from jaxnmpc.geometry import Box
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

P = ArmParams.paper()
Q0 = (0.0, 0.7, -1.6, 0.6)
START = np.asarray(forward_kinematics(P, jnp.asarray(Q0)))
VELOCITY = np.array([0.0, 0.03, 0.0])  # 3 cm/s sideways
CONFIG = nmpc.NMPCConfig.paper()
PCFG = pr.PredictorConfig(window=20)
DURATION = 10.0  # every scene of this module has the same shapes: one compile serves them all
CLEAN = cl.Measurement()


def scene(offset=0.0):
    """A straight line from the tip's start, with a static 5 cm sphere on it at t = 5 s."""
    centre = START + 5.0 * VELOCITY + np.array([0.0, 0.0, offset])
    return Scenario.from_functions(
        q0=Q0, duration=DURATION, desired=lambda t: jnp.asarray(START) + t * jnp.asarray(VELOCITY),
        spheres=[(lambda t: jnp.asarray(centre) + 0.0 * t, 0.05)],
        boxes=[Box(np.array([-0.6, -0.6, -0.6]), np.full(3, 0.05))])


def finite(trace):
    return all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(trace)
               if jnp.issubdtype(x.dtype, jnp.floating))


@pytest.fixture(scope="module")
def sim():
    return jax.jit(lambda s, config, key, m: cl.simulate(s, config, P, key, predictor_config=PCFG,
                                                         measurement=m))


def test_sphere_on_the_path_makes_the_arm_detour(sim):
    with_sphere = scene()
    without = with_sphere.replace(sphere_mask=jnp.zeros(1, bool))
    key = jax.random.PRNGKey(0)
    a, b = sim(with_sphere, CONFIG, key, CLEAN), sim(without, CONFIG, key, CLEAN)
    for tr in (a, b):
        assert finite(tr)
        assert float(jnp.max(jnp.abs(tr.V))) <= 24.0 + 1e-9
        assert not bool(jnp.any(tr.fallback))
    # without the sphere the tip follows the line, straight through where the sphere would be
    assert float(jnp.max(b.dp[2:])) < 0.01
    through = jnp.min(jnp.linalg.norm(b.tip - jnp.asarray(with_sphere.sphere_centers[0, :]),
                                      axis=1))
    assert float(through) < 0.05
    # with it the arm keeps clear, leaving the line by more than the sphere's radius
    assert float(jnp.min(a.clearance)) > 0.0
    assert float(jnp.max(a.dp)) > 0.05


def zigzag_scene():
    """A 5 cm sphere 15 cm above the line, still for 3 s, then dropping towards it and back in a
    triangle wave (10 cm, period 2 s): each turn is a change the predictor cannot foresee."""
    centre = START + 5.0 * VELOCITY + np.array([0.0, 0.0, 0.15])

    def sphere(t):
        phase = jnp.mod((t - 3.0) / 2.0, 1.0)
        drop = jnp.where(t < 3.0, 0.0, 0.05 * jnp.where(phase < 0.5, 4 * phase, 4 - 4 * phase))
        return jnp.asarray(centre) - jnp.array([0.0, 0.0, 1.0]) * drop

    return Scenario.from_functions(
        q0=Q0, duration=DURATION, desired=lambda t: jnp.asarray(START) + t * jnp.asarray(VELOCITY),
        spheres=[(sphere, 0.05)], boxes=[Box(np.array([-0.6, -0.6, -0.6]), np.full(3, 0.05))])


def test_prediction_margin_keeps_more_true_clearance_when_the_motion_turns(sim):
    """Without the margin the bound holds on the predicted sphere only, and the true one comes
    within d_safe after a turn; grown by its measured errors it stays clear. Before the first
    turn the predictions are exact (a still sphere): the margin is nil, both runs agree."""
    zigzag = zigzag_scene()
    key = jax.random.PRNGKey(0)
    off = sim(zigzag, CONFIG, key, CLEAN)
    on = sim(zigzag, CONFIG.replace(prediction_margin=jnp.asarray(1.0)), key, CLEAN)
    assert finite(off) and finite(on)
    d_safe = float(CONFIG.d_safe)
    assert float(jnp.min(off.clearance)) < d_safe - 5e-4
    assert float(jnp.min(on.clearance)) > d_safe + 0.01
    np.testing.assert_allclose(on.V[:7], off.V[:7], rtol=0, atol=1e-12)
    assert float(jnp.max(jnp.abs(on.V[7:] - off.V[7:]))) > 1.0


OFFSETS = (0.15, -0.15, 0.25, 0.3, -0.25)  # five: not a multiple of four devices
GRID = sw.grid(Q=[0.5, 2.0, 4.0, 6.0, 8.0], R=[0.2])  # the same axes, so the same program
KEY = jax.random.PRNGKey(1)


def five_scenes():
    """Scenes off the line. (A sphere exactly on it is a bifurcation, pass left or right, where
    batched and single runs may round differently and then rightly choose different sides.)"""
    scenes = [scene(offset) for offset in OFFSETS]
    return scenes, jax.tree.map(lambda *x: jnp.stack(x), *scenes)


def batched_runs(devices=None):
    """A Monte-Carlo batch of the five scenes, then a five-point sweep of the first one."""
    _, batch = five_scenes()
    mc = sw.monte_carlo(batch, CONFIG, {"Q": np.full(5, 1.0), "R": np.full(5, 0.05)}, params=P,
                        key=KEY, predictor_config=PCFG, devices=devices)
    swept = sw.sweep(scene(OFFSETS[0]), CONFIG, GRID, params=P, key=KEY, predictor_config=PCFG,
                     devices=devices)
    return mc, swept


@pytest.fixture(scope="module")
def batched():
    return batched_runs()


def test_monte_carlo_batch_equals_single_runs(sim, batched):
    (traces, timing), _ = batched
    assert (timing.batch, timing.devices) == (5, 1) and timing.compile_s > 0
    for i, s in enumerate(five_scenes()[0]):
        single = sim(s, CONFIG, KEY, CLEAN)
        np.testing.assert_allclose(traces.q[i], single.q, atol=1e-6)
        np.testing.assert_allclose(traces.clearance[i], single.clearance, atol=1e-6)


def test_sweep_points_equal_single_runs_and_reuse_the_executable(sim, batched):
    _, (traces, timing) = batched
    assert timing.compile_s == 0.0  # the Monte-Carlo batch compiled the same program
    for i in (0, 4):
        config = nmpc.NMPCConfig.paper(R=GRID["R"][i], Q=GRID["Q"][i], clearance_constraint=1.0,
                                       d_safe=0.02)
        single = sim(scene(OFFSETS[0]), config, KEY, CLEAN)
        np.testing.assert_allclose(traces.q[i], single.q, atol=1e-6)
    rows = sw.table(traces, CONFIG, "path", GRID)
    assert [r["Q"] for r in rows] == [0.5, 2.0, 4.0, 6.0, 8.0]
    assert all(np.isfinite(r["min_clearance_m"]) for r in rows)


SHARDED = """
import json, sys
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import test_closed_loop as t
assert len(jax.devices()) == 4, jax.devices()
(mc, tm), (swept, ts) = t.batched_runs()
print("RESULT" + json.dumps(dict(mc=np.asarray(mc.q).tolist(), sweep=np.asarray(swept.q).tolist(),
                                 devices=tm.devices, padded=tm.padded, batch=tm.batch,
                                 sweep_compile=ts.compile_s)))
"""


def test_sharded_over_four_devices_equals_one_device(batched):
    """In a subprocess, since the device count is fixed when JAX starts: the batch axis split
    across 4 forced host devices, 5 instances padded to 8, gives the one-device results."""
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


@pytest.mark.parametrize("name", ["rectangle", "sphere on the path"])
def test_faulty_measurements(sim, name):
    """10 % dropped, 1 % outliers 1 m away, 2 mm noise: finite, no collision, tracking within
    2x of the clean run, the faults counted; and the same key gives bitwise the same trace."""
    s = scenarios.rectangle(duration=DURATION) if name == "rectangle" else scene()
    key = jax.random.PRNGKey(3)
    faulty = cl.Measurement(noise=0.002, dropout=0.1, outlier=0.01)
    clean, bad = sim(s, CONFIG, key, CLEAN), sim(s, CONFIG, key, faulty)
    assert finite(bad) and not bool(jnp.any(bad.fallback))
    assert float(jnp.min(bad.clearance)) > 0.0
    rms = [float(jnp.sqrt(jnp.mean(tr.dp[2:] ** 2))) for tr in (clean, bad)]
    assert rms[1] <= 2 * rms[0], rms
    assert int(bad.skipped[-1, 0]) > 0
    # 1 % outliers in 20 samples may draw none: a run with many checks that they are gated
    many = sim(s, CONFIG, key, cl.Measurement(noise=0.002, dropout=0.1, outlier=0.2))
    assert int(many.rejected[-1, 0]) > 0 and finite(many)
    assert float(jnp.min(many.clearance)) > 0.0
    assert float(jnp.sqrt(jnp.mean(many.dp[2:] ** 2))) <= 2 * rms[0]
    again = sim(s, CONFIG, key, faulty)
    for x, y in zip(jax.tree.leaves(bad), jax.tree.leaves(again), strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def test_other_weights_and_scenes_of_the_same_shapes_do_not_recompile(sim):
    key = jax.random.PRNGKey(0)
    size = sim._cache_size()
    sim(scenarios.rectangle(duration=DURATION), nmpc.NMPCConfig.soft_only(Q=3.0, R=0.2), key,
        cl.Measurement(noise=0.01))
    sim(scene(0.2), nmpc.NMPCConfig.soft_only(d_safe=0.05, clearance_constraint=1.0), key, CLEAN)
    assert sim._cache_size() == size


def test_bad_grid_names_the_axis():
    with pytest.raises(ValueError, match="unknown axis 'q'"):
        sw.check_grid({"q": np.ones(2)})
    with pytest.raises(ValueError, match="grid.mass_scale"):
        sw.check_grid({"mass_scale": np.array([1.0, -1.0])})
    with pytest.raises(ValueError, match="lengths"):
        sw.check_grid({"Q": np.ones(2), "R": np.ones(3)})


def test_the_controller_must_sample_at_the_scenes_period():
    with pytest.raises(ValueError, match=r"NMPCConfig\.T: .* T = 0\.5 s, got 0\.25"):
        cl.simulate(scene(), nmpc.NMPCConfig.paper(T=0.25), P, KEY)


def test_padded_runs_of_both_modes_equal_their_own_runs(sim):
    """A path scene and a shorter target scene, padded to one length, run in one compiled
    program (as `jaxnmpc paper` runs its two scenes) and give `simulate`'s trace of each."""
    shared = jax.jit(lambda padded, key: cl.simulate_padded(padded, CONFIG, P, key,
                                                            predictor_config=PCFG,
                                                            measurement=CLEAN))
    path = scenarios.rectangle(duration=DURATION)  # the shapes of this module's `sim`
    target = scenarios.moving_target(duration=DURATION - 2.0)
    for s in (path, target):
        padded = cl.pad(s, path.steps)
        assert padded.scenario.desired.shape == path.desired.shape
        trace, alone = shared(padded, KEY), sim(s, CONFIG, KEY, CLEAN)
        n = s.steps
        for name, a, b in zip(cl.Trace._fields, trace, alone, strict=True):
            # float64: the two programs differ only in how XLA orders the same arithmetic
            np.testing.assert_allclose(np.asarray(a)[:n], b, rtol=1e-9, atol=1e-12,
                                       err_msg=f"{s.mode}: {name}")
            assert not np.any(np.asarray(a)[n:]), name  # the skipped tail
    assert shared._cache_size() == 1
    with pytest.raises(ValueError, match="pad: steps"):
        cl.pad(path, path.steps - 1)
