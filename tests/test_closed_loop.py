"""Closed-loop runs (jaxnmpc/closed_loop.py): a detour around a sphere on the path, a prediction
margin, measurement faults, determinism, no recompilation, both paper modes in one program."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    CLEAN,
    LINE_BOX,
    LINE_DURATION,
    LINE_Q0,
    LINE_START,
    LINE_VELOCITY,
    LOOP_CONFIG,
    LOOP_PREDICTOR,
    P,
    compiled_programs,
    finite,
    line_path,
    line_scene,
    simulate,
)

from jaxnmpc import closed_loop, compiler, nmpc, scenarios
from jaxnmpc.scenarios import Scenario

KEY = jax.random.PRNGKey(1)


@pytest.fixture(scope="module")
def sim():
    return simulate


def test_sphere_on_the_path_makes_the_arm_detour(sim):
    """(~45 s under load: the first call of `helpers.simulate`, whose float64 closed loop this
    file's other tests and test_sweep.py's, run in this file's worker, reuse.)"""
    with_sphere = line_scene()
    without = with_sphere.replace(
        obstacles=with_sphere.obstacles.replace_stacked(sphere_mask=jnp.zeros(1, bool)))
    key = jax.random.PRNGKey(0)
    a, b = sim(with_sphere, LOOP_CONFIG, key, CLEAN), sim(without, LOOP_CONFIG, key, CLEAN)
    for tr in (a, b):
        assert finite(tr)
        assert float(jnp.max(jnp.abs(tr.V))) <= 24.0 + 1e-9
        assert not bool(jnp.any(tr.fallback))
    # without the sphere the tip follows the line, straight through where the sphere would be
    assert float(jnp.max(b.tracking_error[2:])) < 0.01
    centre = with_sphere.obstacles.spheres.center[0, :]
    through = jnp.min(jnp.linalg.norm(b.tip - jnp.asarray(centre), axis=1))
    assert float(through) < 0.05
    # with it the arm keeps clear, leaving the line by more than the sphere's radius
    assert float(jnp.min(a.clearance)) > 0.0
    assert float(jnp.max(a.tracking_error)) > 0.05


def zigzag_scene():
    """A 5 cm sphere 15 cm above the line, still for 3 s, then dropping towards it and back in a
    triangle wave (14 cm, period 3 s): each turn is a change the predictor cannot foresee.
    (With the predictor's change-of-step input, the former 10 cm and 2 s left the run without
    the margin only 0.09 mm inside d_safe.)"""
    centre = LINE_START + 5.0 * LINE_VELOCITY + np.array([0.0, 0.0, 0.15])

    def sphere(t):
        phase = jnp.mod((t - 3.0) / 3.0, 1.0)
        drop = jnp.where(t < 3.0, 0.0, 0.07 * jnp.where(phase < 0.5, 4 * phase, 4 - 4 * phase))
        return jnp.asarray(centre) - jnp.array([0.0, 0.0, 1.0]) * drop

    return Scenario.from_functions(q0=LINE_Q0, duration=LINE_DURATION, desired=line_path,
                                   spheres=[(sphere, 0.05)], boxes=[LINE_BOX])


def test_prediction_margin_keeps_more_true_clearance_when_the_motion_turns(sim):
    """Without the margin the bound holds on the predicted sphere only, and the true one comes
    within d_safe after a turn; with it the true one stays clear, its near steps bounded by
    its reach (the default) or every step by its forecast's measured errors
    (`reach_steps` = 0, traced: the same program). Before the first turn the predictions are
    exact (a still sphere): the forecast's margin is nil and that run agrees with the one
    without; the reach is the prior speed's at the first sample (one measurement, no speed
    yet) and nil after it (a sphere measured still)."""
    zigzag = zigzag_scene()
    key = jax.random.PRNGKey(0)
    off = sim(zigzag, LOOP_CONFIG, key, CLEAN)
    on = LOOP_CONFIG.replace(prediction_margin=jnp.asarray(1.0))
    near, forecast = sim(zigzag, on, key, CLEAN), sim(zigzag, on.replace(reach_steps=0.0), key,
                                                      CLEAN)
    assert finite(off) and finite(near) and finite(forecast)
    d_safe = float(LOOP_CONFIG.d_safe)
    assert float(jnp.min(off.clearance)) < d_safe - 5e-4
    assert float(jnp.min(near.clearance)) > d_safe
    assert float(jnp.min(forecast.clearance)) > d_safe + 0.01
    np.testing.assert_allclose(forecast.V[:7], off.V[:7], rtol=0, atol=1e-12)
    prior = float(on.obstacle_speed) * on.T
    np.testing.assert_allclose(near.margin[0, 0, :2], [prior, 2 * prior], rtol=1e-12)
    np.testing.assert_allclose(near.margin[1:7, 0], 0.0, atol=1e-12)
    for run in (near, forecast):
        assert float(jnp.max(jnp.abs(run.V[7:] - off.V[7:]))) > 1.0


@pytest.mark.parametrize("name", ["rectangle", "sphere on the path"])
def test_faulty_measurements(sim, name):
    """10 % dropped, 1 % outliers 1 m away, 2 mm noise: finite, no collision, tracking within
    2x of the clean run, the faults counted; and the same key gives bitwise the same trace."""
    s = scenarios.rectangle(duration=LINE_DURATION) if name == "rectangle" else line_scene()
    key = jax.random.PRNGKey(3)
    faulty = closed_loop.MeasurementNoise(noise=0.002, dropout=0.1, outlier=0.01)
    clean, bad = sim(s, LOOP_CONFIG, key, CLEAN), sim(s, LOOP_CONFIG, key, faulty)
    assert finite(bad) and not bool(jnp.any(bad.fallback))
    assert float(jnp.min(bad.clearance)) > 0.0
    rms = [float(jnp.sqrt(jnp.mean(tr.tracking_error[2:] ** 2))) for tr in (clean, bad)]
    assert rms[1] <= 2 * rms[0], rms
    assert int(bad.skipped[-1, 0]) > 0
    # 1 % outliers in 20 samples may draw none: a run with many checks that they are gated
    noisy = closed_loop.MeasurementNoise(noise=0.002, dropout=0.1, outlier=0.2)
    many = sim(s, LOOP_CONFIG, key, noisy)
    assert int(many.rejected[-1, 0]) > 0 and finite(many)
    assert float(jnp.min(many.clearance)) > 0.0
    assert float(jnp.sqrt(jnp.mean(many.tracking_error[2:] ** 2))) <= 2 * rms[0]
    again = sim(s, LOOP_CONFIG, key, faulty)
    for x, y in zip(jax.tree.leaves(bad), jax.tree.leaves(again), strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)


def test_other_weights_and_scenes_of_the_same_shapes_do_not_recompile(sim):
    key = jax.random.PRNGKey(0)
    size = compiled_programs(sim)
    # Q a weakly typed array where the preset's is a strong one (`_validate.as_array`)
    sim(scenarios.rectangle(duration=LINE_DURATION),
        nmpc.NMPCConfig.soft_only(Q=jnp.asarray(3.0), R=0.2), key,
        closed_loop.MeasurementNoise(noise=0.01))
    sim(line_scene(0.2), nmpc.NMPCConfig.soft_only(d_safe=0.05, clearance_constraint=1.0), key,
        CLEAN)
    assert compiled_programs(sim) == size


def test_the_controller_must_sample_at_the_scenes_period():
    with pytest.raises(ValueError, match=r"NMPCConfig\.T: .* T = 0\.5 s, got 0\.25"):
        closed_loop.simulate(line_scene(), nmpc.NMPCConfig.paper(T=0.25), P, KEY)


def test_padded_runs_of_both_modes_equal_their_own_runs(sim):
    """A path scene and a shorter target scene, padded to one length, run in one compiled
    program (as `jaxnmpc paper` runs its two scenes) and give `simulate`'s trace of each.
    (~1.5 minutes under load: the padded and the target-mode programs, the only check that
    `jaxnmpc paper`'s shared program computes each scene's own run.)"""
    shared = compiler.jit(lambda padded, key: closed_loop.simulate(
        padded, LOOP_CONFIG, P, key, predictor_config=LOOP_PREDICTOR, measurement=CLEAN))
    path = scenarios.rectangle(duration=LINE_DURATION)  # the shapes of this module's `sim`
    target = scenarios.moving_target(duration=LINE_DURATION - 2.0)
    for s in (path, target):
        padded = closed_loop.pad(s, path.steps)
        assert padded.scenario.desired.shape == path.desired.shape
        trace, alone = shared(padded, KEY), sim(s, LOOP_CONFIG, KEY, CLEAN)
        n = s.steps
        for name, a, b in zip(closed_loop.Trace._fields, trace, alone, strict=True):
            # float64: the two programs differ only in how XLA orders the same arithmetic; the
            # solve amplifies that round-off by the cost's condition (~1e6 along its flattest
            # direction), an error on the scale of the field, not of each element: 1.1e-9 V
            # measured in a voltage of 0.017 V (range 24 V), so 1e-8 of the field's largest
            scale = float(np.max(np.abs(np.asarray(b, float)))) if np.size(b) else 0.0
            np.testing.assert_allclose(np.asarray(a)[:n], b, rtol=1e-8,
                                       atol=max(1e-8 * scale, 1e-12), err_msg=f"{s.mode}: {name}")
            assert not np.any(np.asarray(a)[n:]), name  # the skipped tail
    assert compiled_programs(shared) == 1
    with pytest.raises(ValueError, match="pad: steps"):
        closed_loop.pad(path, path.steps - 1)
