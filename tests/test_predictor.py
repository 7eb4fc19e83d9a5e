import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import predictor as pr
from jaxnmpc import scenarios

T = 0.5
HORIZON = 5
CFG = pr.PredictorConfig(window=40)  # a smaller window keeps the tests quick


def run(cfg, path, key=0):
    """Feed `path` (K, 3) and return the final state and the max horizon error at each k."""

    def go(path):
        s = pr.init(cfg, jax.random.PRNGKey(key))

        def body(s, k):
            s = pr.update(s, path[k])
            pred = pr.predict(s, HORIZON)
            truth = jax.lax.dynamic_slice(path, (k + 1, 0), (HORIZON, 3))
            return s, jnp.max(jnp.linalg.norm(pred - truth, axis=1))

        return jax.lax.scan(body, s, jnp.arange(path.shape[0] - HORIZON))

    return jax.jit(go)(path)


@pytest.fixture(scope="module")
def obstacle_path():
    t = jnp.arange(96) * T
    return jax.vmap(scenarios.paper_obstacle)(t)


def test_learns_straight_line():
    t = jnp.arange(40)[:, None] * T
    path = jnp.array([[0.3, -0.2, 0.1]]) + t * jnp.array([[0.02, 0.01, -0.015]])
    _, err = run(CFG, path)
    assert float(jnp.max(err[10:])) < 1e-4


def test_beats_constant_velocity_on_paper_obstacle(obstacle_path):
    _, err_nn = run(CFG, obstacle_path)
    _, err_cv = run(pr.PredictorConfig(kind="cv", window=40), obstacle_path)
    _, err_ca = run(pr.PredictorConfig(kind="ca", window=40), obstacle_path)
    after = slice(41, None)
    assert float(jnp.max(err_nn[after])) < float(jnp.max(err_cv[after])) / 3
    assert float(jnp.max(err_nn[after])) < float(jnp.max(err_ca[after]))


def test_lm_step_never_increases_window_loss(obstacle_path):
    s = pr.init(CFG, jax.random.PRNGKey(3))
    update = jax.jit(pr.update)
    step = jax.jit(pr.lm_step)
    loss = jax.jit(pr.window_loss)
    for k in range(30):
        s = update(s, obstacle_path[k])
        if k > 4:
            before = float(loss(s.weights, s))
            after = float(loss(step(s).weights, s))
            assert after <= before


def test_closed_form_jacobian_matches_autodiff(obstacle_path):
    s = pr.init(CFG, jax.random.PRNGKey(1))
    for k in range(20):
        s = pr.update(s, obstacle_path[k])
    flat, unravel = jax.flatten_util.ravel_pytree(s.weights)
    auto = jax.jacfwd(lambda th: pr._residuals(unravel(th), s))(flat)
    np.testing.assert_allclose(pr._jacobian(s.weights, s.inputs, s.valid), auto, atol=1e-12)


def test_missing_and_non_finite_measurements_are_skipped(obstacle_path):
    update = jax.jit(pr.update)
    s = pr.init(CFG, jax.random.PRNGKey(0))
    for k in range(20):
        s = update(s, obstacle_path[k])
    before = s
    for bad in (jnp.array([jnp.nan, 0.0, 0.0]), jnp.array([0.0, jnp.inf, 0.0]),
                jnp.full(3, -jnp.inf)):
        s = update(s, bad)
    assert int(s.skipped) == 3
    assert int(s.samples) == int(before.samples)
    for a, b in zip(jax.tree.leaves(before.weights), jax.tree.leaves(s.weights), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(s.valid, before.valid)
    # the history rolled on with the model's own predictions
    np.testing.assert_allclose(s.history[0], pr.predict(before, 3)[-1], atol=1e-12)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(s))
    # and tracking resumes when measurements come back
    for k in range(23, 40):
        s = update(s, obstacle_path[k])
    assert float(jnp.linalg.norm(pr.predict(s, 1)[0] - obstacle_path[40])) < 2e-3


def test_outlier_is_rejected_then_a_real_jump_accepted(obstacle_path):
    update = jax.jit(pr.update)
    s = pr.init(CFG, jax.random.PRNGKey(0))
    for k in range(20):
        s = update(s, obstacle_path[k])
    jump = jnp.array([[1.0, 0.0, 0.0]])
    s1 = update(s, obstacle_path[20] + jump[0])
    assert int(s1.rejected) == 1 and int(s1.samples) == int(s.samples)
    # the object really is 1 m away now: after `outlier_patience` tries it is believed
    moved = obstacle_path[21:30] + jump
    for p in moved:
        s1 = update(s1, p)
    assert float(jnp.linalg.norm(s1.history[0] - moved[-1])) < 1e-12


def test_weights_stay_finite_under_garbage():
    update = jax.jit(pr.update)
    s = pr.init(CFG, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    for _ in range(30):
        s = update(s, jnp.asarray(rng.normal(size=3) * 1e6))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(s.weights))
    assert bool(jnp.all(jnp.isfinite(pr.predict(s, HORIZON))))
    fresh = pr.reset(s, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(fresh.weights.W2, 0.0)


def test_vmap_equals_loop_and_is_deterministic(obstacle_path):
    paths = jnp.stack([obstacle_path[:30], obstacle_path[:30] + 0.1, obstacle_path[:30][::-1]])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)

    def feed(key, path):
        s = pr.init(CFG, key)
        s = jax.lax.fori_loop(0, path.shape[0], lambda k, s: pr.update(s, path[k]), s)
        return pr.predict(s, HORIZON)

    batched = jax.jit(jax.vmap(feed))(keys, paths)
    single = jax.jit(feed)
    for key, path, b in zip(keys, paths, batched, strict=True):
        np.testing.assert_allclose(single(key, path), b, atol=1e-10)
    np.testing.assert_array_equal(single(keys[0], paths[0]), single(keys[0], paths[0]))


def test_baselines_are_exact_on_their_own_motions():
    t = jnp.arange(12)[:, None] * T
    quad = (0.1 + 0.02 * t + 0.003 * t**2) * jnp.ones((1, 3))
    _, err = run(pr.PredictorConfig(kind="ca", window=8), quad)
    assert float(jnp.max(err[4:])) < 1e-12


@pytest.mark.parametrize("field,value", [("window", 0), ("kind", "rnn"), ("damping", -1.0),
                                         ("outlier_gate", float("nan"))])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        pr.PredictorConfig(**{field: value})
