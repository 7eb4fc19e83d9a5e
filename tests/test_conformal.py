"""The online conformal margin (docs/conformal.md): the quantile-tracking rule's guarantee, its
use by the controller, its miscoverage metric; and the adversarial motions it is judged on
(sensor gaps included). The predictor's bookkeeping of q_j is tested against a brute force in
test_predictor.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import synthetic_trace

from jaxnmpc import closed_loop, compiler, controller, metrics, nmpc, predictor, scenarios
from jaxnmpc.geometry import clearance
from jaxnmpc.params import ArmParams


def track(errors, scales, alpha, gain):
    """The bounds s_k * scale_k in force before each error of a stream (n, L), s from 1."""
    def body(s, x):
        e, scale = x
        bound = s * scale
        return predictor.conformal_step(s, e, bound, alpha, gain), bound

    run = compiler.jit(lambda e, s: jax.lax.scan(body, jnp.ones(e.shape[1]), (e, s))[1])
    return run(errors, scales)


@pytest.mark.parametrize("alpha", [0.05, 0.2])
def test_adaptive_conformal_covers_at_its_level_under_a_shift(alpha):
    """Whatever the stream, the share of errors above the bound in force is alpha to within
    (max s / gain + 1) / n (the quantile-tracking bound of Angelopoulos, Candes and
    Tibshirani 2023, Prop. 1, on the score error / scale):
    here heavy-tailed errors whose size jumps 10x halfway while the scale the bound is
    measured in does not follow (the worst case for a scaled score), one stream per lead."""
    n, L, gain = 4000, 3, 0.5
    rng = np.random.default_rng(0)
    size = np.where(np.arange(n) < n // 2, 0.01, 0.1)[:, None] * np.array([1.0, 2.0, 4.0])
    errors = size * rng.standard_exponential((n, L)) ** 1.5
    scale = np.broadcast_to(0.02 * np.array([1.0, 2.0, 4.0]), (n, L))
    bound = np.asarray(track(jnp.asarray(errors), jnp.asarray(scale), alpha, gain))
    share = np.mean(errors > bound, axis=0)
    slack = (np.max(bound / scale, axis=0) / gain + 1) / n
    assert np.all(np.abs(share - alpha) <= slack), (share, slack)
    assert np.all(slack < alpha / 2)  # the guarantee says something at this n
    # and it adapts: after the shift it covers the new errors at its level within 500 samples
    late = slice(n // 2 + 500, n)
    np.testing.assert_allclose(np.mean(errors[late] > bound[late], axis=0), alpha,
                               atol=0.4 * alpha + 0.01)


def test_controller_grows_each_sphere_by_its_conformal_bound():
    """With margin_rule "conformal" the radius at step j grows by min(q_j, cap), not e_j."""
    config = nmpc.NMPCConfig.soft_only()
    scene = scenarios.rectangle(duration=2.0)
    state = controller.init(config, ArmParams.paper(), spheres=2, boxes=1,
                            key=jax.random.PRNGKey(0))
    first = scene.obstacles.spheres.center[0, 0]
    z = jnp.stack([first, first + 0.4])
    state = controller.perceive(state, controller.Measurements(z), tracked=False)
    q = jnp.array([[0.001, 0.002, 0.01, 0.03, 0.2], [0.0, 0.1, 0.0, 0.0, 0.004]])
    state = state._replace(spheres=state.spheres._replace(quantile=q, error=2 * q + 0.01))
    world = controller.World(scene.obstacles.moved(jnp.zeros((2, 3)), jnp.array([0.1, 0.05]))
                             .replace_stacked(sphere_mask=jnp.ones(2, bool)))
    x = jnp.concatenate([scene.q0, scene.qd0])
    cap = 0.05
    on = config.replace(prediction_margin=1.0, margin_rule="conformal", margin_cap=cap,
                        reach_steps=0.0)  # the forecast's bound alone: no near steps held
    _, _, grown = controller.horizon_obstacles(state._replace(config=on), x, world,
                                               jnp.zeros((config.Np, 3)))
    np.testing.assert_allclose(grown.spheres.radius,
                               jnp.array([[0.1, 0.05]]) + np.minimum(q, cap).T, rtol=1e-12)
    with pytest.raises(ValueError, match="margin_rule"):
        config.replace(margin_rule="quantile")


def test_margin_misses_equal_a_brute_force_count():
    """Per lead j, the forecasts made at k >= j + 1 whose error |predicted[k, s, j-1] -
    truth[k + j, s]| exceeds the margin they carried, over the live slots, counted by loops."""
    K, S, Np = 12, 2, 4
    trace = synthetic_trace(K, S=S, Np=Np)
    rng = np.random.default_rng(1)
    trace = trace._replace(margin=rng.uniform(0.0, 3.0, (K, S, Np)))
    live = np.array([True, False])
    misses, counts = metrics.margin_misses(trace, live)
    pred, truth, margin = trace.predicted_spheres, trace.spheres, trace.margin
    for j in range(1, Np + 1):
        m = c = 0
        for k in range(j + 1, K - j):
            for s in np.flatnonzero(live):
                c += 1
                m += np.linalg.norm(pred[k, s, j - 1] - truth[k + j, s]) > margin[k, s, j - 1]
        assert (misses[j - 1], counts[j - 1]) == (m, c)
    assert 0 < misses.sum() < counts.sum()
    # a batch of two runs counts both; a margin of inf covers everything
    both = jax.tree.map(lambda x: np.stack([x, x]), trace)
    np.testing.assert_array_equal(metrics.margin_misses(both, live), (2 * misses, 2 * counts))
    covered = trace._replace(margin=np.full((K, S, Np), np.inf))
    assert metrics.margin_misses(covered)[0].sum() == 0


@pytest.fixture(scope="module")
def adversarial():
    return scenarios.adversarial_scenes(5, 8, 20.0)


def test_adversarial_scenes_are_seeded_and_of_each_family(adversarial):
    scenes, families = adversarial
    assert families == list(scenarios.ADVERSARIAL) * 2
    again, _ = scenarios.adversarial_scenes(5, 8, 20.0)
    for a, b in zip(jax.tree.leaves(scenes), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)
    c = np.asarray(scenes.obstacles.spheres.center)[:, :, 0]  # (8, L, 3)
    velocity = np.diff(c, axis=1) / scenes.T
    speed = np.linalg.norm(velocity, axis=-1)
    assert np.all(speed < 0.15)  # [m/s] fast for this scene, not beyond the arm
    turn = np.linalg.norm(np.diff(velocity, axis=1), axis=-1).max(axis=1)
    still = (speed < 1e-9).mean(axis=1)
    seen = np.asarray(scenes.sphere_seen)[:, :, 0]
    for i, family in enumerate(families):
        assert turn[i] > 0.03, family  # each motion changes its velocity abruptly somewhere
        assert (still[i] > 0.1) == (family == "stop_and_go")
        assert (seen[i].mean() < 0.9) == (family == "gaps") and seen[i, 0]
    params = ArmParams.paper()
    for i in range(len(families)):
        scene = jax.tree.map(lambda x, i=i: x[i], scenes)
        start = float(clearance(params, scene.q0, scene.obstacles.at(0)))
        assert start >= scenarios.START_CLEARANCE
    with pytest.raises(ValueError, match="motions"):
        scenarios.motion_scenes("smooth", 0, 1)


def test_an_unseen_sphere_is_a_missing_measurement(adversarial):
    scenes, families = adversarial
    i = families.index("gaps")
    scene = jax.tree.map(lambda x: x[i], scenes)
    seen = np.asarray(scene.sphere_seen)[:, 0]
    k_gap, k_seen = int(np.argmin(seen)), 0
    m = closed_loop.MeasurementNoise()
    key = jax.random.PRNGKey(0)
    assert np.all(np.isnan(closed_loop.measure(key, scene, k_gap, m).spheres))
    np.testing.assert_array_equal(closed_loop.measure(key, scene, k_seen, m).spheres,
                                  scene.obstacles.spheres.center[k_seen])
    padded = closed_loop.pad(scene, scene.steps + 3).scenario
    assert padded.sphere_seen.shape == (scene.sphere_seen.shape[0] + 3, 1)
    with pytest.raises(ValueError, match="sphere_seen"):
        scene.replace(sphere_seen=jnp.ones((3, 1), bool))
