import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import optimised

from jaxnmpc import compiler, predictor, scenarios

T = 0.5
HORIZON = 5
CFG = predictor.PredictorConfig(window=40)  # a smaller window keeps the tests quick
RLS = predictor.PredictorConfig(method="rls")
METHODS = pytest.mark.parametrize("cfg", [CFG, RLS], ids=["window", "rls"])


def run(cfg, path, key=0):
    """Feed `path` (K, 3) and return the final state and the max horizon error at each k."""

    def go(path):
        s = predictor.init(cfg, jax.random.PRNGKey(key))

        def body(s, k):
            s = predictor.update(s, path[k])
            pred = predictor.predict(s, HORIZON)
            truth = jax.lax.dynamic_slice(path, (k + 1, 0), (HORIZON, 3))
            return s, jnp.max(jnp.linalg.norm(pred - truth, axis=1))

        return jax.lax.scan(body, s, jnp.arange(path.shape[0] - HORIZON))

    return compiler.jit(go)(path)


@pytest.fixture(scope="module")
def obstacle_path():
    t = scenarios.sample_times(96, T)
    return jax.vmap(scenarios.paper_obstacle)(t)


@METHODS
def test_learns_straight_line(cfg):
    t = scenarios.sample_times(40, T)[:, None]
    path = jnp.array([[0.3, -0.2, 0.1]]) + t * jnp.array([[0.02, 0.01, -0.015]])
    _, err = run(cfg, path)
    assert float(jnp.max(err[10:])) < 1e-4


@METHODS
def test_beats_constant_velocity_on_paper_obstacle(obstacle_path, cfg):
    _, err_nn = run(cfg, obstacle_path)
    _, err_cv = run(predictor.PredictorConfig(kind="cv", window=40), obstacle_path)
    _, err_ca = run(predictor.PredictorConfig(kind="ca", window=40), obstacle_path)
    after = slice(41, None)
    assert float(jnp.max(err_nn[after])) < float(jnp.max(err_cv[after])) / 3
    assert float(jnp.max(err_nn[after])) < float(jnp.max(err_ca[after]))


def test_lm_step_never_increases_window_loss(obstacle_path):
    s = predictor.init(CFG, jax.random.PRNGKey(3))
    loss = compiler.jit(predictor.window_loss)
    for k in range(30):
        s = update(s, obstacle_path[k])
        if k > 4:
            before = float(loss(s.weights, s))
            after = float(loss(lm_step(s).weights, s))
            assert after <= before


def dense_lm_step(state, return_step=False):
    """Reference: the Levenberg-Marquardt step as first written, with the dense (3N, 133)
    Jacobian from autodiff and a dense 133 x 133 solve; optionally also the step (133,)."""
    flat, unravel = jax.flatten_util.ravel_pytree(state.weights)
    res = lambda th: predictor.window_residuals(unravel(th), state)  # noqa: E731
    r, J = res(flat), jax.jacfwd(res)(flat)
    JtJ, lam = J.T @ J, state.damping
    A = JtJ + lam * (jnp.diag(jnp.diag(JtJ)) + jnp.eye(flat.size))
    step = -jnp.linalg.solve(A, J.T @ r)
    old, new = 0.5 * jnp.sum(r * r), 0.5 * jnp.sum(res(flat + step) ** 2)
    accept = jnp.isfinite(new) & (new < old) & jnp.all(jnp.isfinite(step))
    lam = jnp.clip(jnp.where(accept, lam / 3.0, lam * 4.0), 1e-9, 1e6)
    out = state._replace(weights=unravel(jnp.where(accept, flat + step, flat)), damping=lam,
                         loss=jnp.where(accept, new, old))
    return (out, step) if return_step else out


def flat(weights):
    return jax.flatten_util.ravel_pytree(weights)[0]


# jitted once for every state of the tests below (eagerly, each call dispatches op by op)
update = compiler.jit(predictor.update)
dense = compiler.jit(dense_lm_step, static_argnames="return_step")
lm_step = compiler.jit(predictor.lm_step)
structured_step = compiler.jit(lambda s: flat(predictor.lm_increment(s)))


def bookkept(cfg, path, samples, key=2):
    """The state an update hands its LM steps: `samples - 1` full updates, then the last
    measurement's window bookkeeping alone."""
    s = predictor.init(cfg, jax.random.PRNGKey(key))
    for k in range(samples - 1):
        s = update(s, path[k % path.shape[0]])
    bare = predictor.PredictorConfig(window=cfg.window, iterations=0)
    s = update(s._replace(config=bare), path[(samples - 1) % path.shape[0]])
    return s._replace(config=cfg)


@pytest.mark.parametrize("samples", [6, 25, 60])  # window part full, nearly full, full and wrapped
@pytest.mark.parametrize("damping", [1e-6, 1e-2, 10.0])
def test_structured_lm_step_equals_dense_step(obstacle_path, samples, damping):
    s = bookkept(CFG, obstacle_path, samples)._replace(damping=jnp.asarray(damping))
    ref, ref_step = dense(s, return_step=True)
    step = structured_step(s)
    size = float(jnp.max(jnp.abs(ref_step)))
    assert size > 1e-5  # a real step, accepted or not
    np.testing.assert_allclose(step, ref_step, rtol=0, atol=1e-5 * size)
    got = lm_step(s)
    np.testing.assert_allclose(flat(got.weights), flat(ref.weights), rtol=0, atol=1e-5)
    np.testing.assert_allclose(got.damping, ref.damping, rtol=1e-12)
    np.testing.assert_allclose(got.loss, ref.loss, rtol=1e-5)


def test_structured_lm_step_on_a_fresh_and_a_rejecting_state(obstacle_path):
    s = predictor.init(CFG, jax.random.PRNGKey(4))
    # nothing in the window: the ridge alone, a zero step, rejected (the loss cannot fall)
    got, ref = lm_step(s), dense(s)
    np.testing.assert_allclose(flat(got.weights), flat(ref.weights), atol=1e-12)
    np.testing.assert_allclose(got.damping, ref.damping)
    # three pairs and almost no damping: the Gauss-Newton step overshoots and is rejected
    s = bookkept(CFG, obstacle_path, 6)._replace(damping=jnp.asarray(1e-6))
    got, ref = lm_step(s), dense(s)
    assert float(ref.damping) > 1e-6  # rejected
    np.testing.assert_allclose(got.damping, ref.damping, rtol=1e-12)
    np.testing.assert_array_equal(flat(got.weights), flat(s.weights))


def test_update_equals_bookkeeping_then_dense_steps(obstacle_path):
    """`update` runs its iterations on a carry that reuses each trial's forward pass: the result
    must be that of the dense steps run one after another on the updated window."""
    cfg = predictor.PredictorConfig(window=40, iterations=3)
    s = predictor.init(cfg, jax.random.PRNGKey(5))
    for k in range(45):
        got = update(s, obstacle_path[k])
        ref = update(s._replace(config=predictor.PredictorConfig(window=40, iterations=0)),
                     obstacle_path[k])._replace(config=s.config)
        if int(ref.head) != int(s.head):  # a pair entered the window: the steps ran
            for _ in range(cfg.iterations):
                ref = dense(ref)
        np.testing.assert_allclose(flat(got.weights), flat(ref.weights), rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.damping, ref.damping, rtol=1e-12)
        s = got


@METHODS
def test_missing_and_non_finite_measurements_are_skipped(obstacle_path, cfg):
    s = predictor.init(cfg, jax.random.PRNGKey(0))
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
    np.testing.assert_array_equal(s.covariance, before.covariance)
    # the history rolled on with the model's own predictions
    np.testing.assert_allclose(s.history[0], predictor.predict(before, 3)[-1], atol=1e-12)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(s))
    # and tracking resumes when measurements come back
    for k in range(23, 40):
        s = update(s, obstacle_path[k])
    assert float(jnp.linalg.norm(predictor.predict(s, 1)[0] - obstacle_path[40])) < 2e-3


@METHODS
def test_outlier_is_rejected_then_a_real_jump_accepted(obstacle_path, cfg):
    s = predictor.init(cfg, jax.random.PRNGKey(0))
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


@METHODS
def test_a_network_far_off_does_not_reject_a_measurement_on_the_steady_course(obstacle_path,
                                                                              cfg):
    """A network thrown 1 m off (an overfit to one abrupt turn, as the adversarial scenes
    provoke) would gate every true measurement as an outlier and never learn again; one on the
    constant-velocity extrapolation is accepted, and a real outlier still rejected."""
    s = predictor.init(cfg, jax.random.PRNGKey(0))
    for k in range(20):
        s = update(s, obstacle_path[k])
    w = s.weights
    off = s._replace(weights=w._replace(b2=w.b2 + 1.0 / float(cfg.output_scale)))
    assert float(jnp.linalg.norm(predictor.one_step(off) - obstacle_path[20])) > 0.9
    steady = 2 * off.history[0] - off.history[1]
    accepted = update(off, steady)
    assert int(accepted.rejected) == 0 and int(accepted.samples) == int(off.samples) + 1
    assert int(update(off, steady + jnp.array([0.0, 0.0, 1.0])).rejected) == 1
    # with `bounded_change` the same network predicts no larger a change of step than any it
    # was trained on: its forecast stays within that of the steady course
    bounded = off._replace(config=off.config.replace(bounded_change=True))
    largest = float(bounded.largest_change) * float(cfg.output_scale)
    targets = np.diff(np.asarray(obstacle_path[1:20]), n=2, axis=0)  # the pairs of k = 3..19
    np.testing.assert_allclose(largest, np.linalg.norm(targets, axis=1).max(), rtol=1e-6)
    gap = float(jnp.linalg.norm(predictor.one_step(bounded) - steady))
    assert gap == pytest.approx(largest, rel=1e-6)


@METHODS
def test_weights_stay_finite_under_garbage(cfg):
    s = predictor.init(cfg, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    for _ in range(30):
        s = update(s, jnp.asarray(rng.normal(size=3) * 1e6))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(s.weights))
    assert bool(jnp.all(jnp.isfinite(predictor.predict(s, HORIZON))))
    fresh = predictor.reset(s, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(fresh.weights.W2, 0.0)


@METHODS
def test_vmap_equals_loop_and_is_deterministic(obstacle_path, cfg):
    paths = jnp.stack([obstacle_path[:30], obstacle_path[:30] + 0.1, obstacle_path[:30][::-1]])
    keys = jax.random.split(jax.random.PRNGKey(0), 3)

    def feed(key, path):
        s = predictor.init(cfg, key)
        s = jax.lax.fori_loop(0, path.shape[0], lambda k, s: predictor.update(s, path[k]), s)
        return predictor.predict(s, HORIZON)

    batched = compiler.jit(jax.vmap(feed))(keys, paths)
    single = compiler.jit(feed)
    for key, path, b in zip(keys, paths, batched, strict=True):
        np.testing.assert_allclose(single(key, path), b, atol=1e-10)
    np.testing.assert_array_equal(single(keys[0], paths[0]), single(keys[0], paths[0]))


def test_baselines_are_exact_on_their_own_motions():
    t = scenarios.sample_times(12, T)[:, None]
    quad = (0.1 + 0.02 * t + 0.003 * t**2) * jnp.ones((1, 3))
    _, err = run(predictor.PredictorConfig(kind="ca", window=8), quad)
    assert float(jnp.max(err[4:])) < 1e-12


SCORED = predictor.PredictorConfig(window=20, error_horizon=4, error_window=6)


def brute_force_error(forecasts, measured, accepted, L, W):
    """e_j at every sample, recomputed from the whole history: the forecast made at sample i for
    i + j (forecasts[i, j - 1]) against the measurement at i + j, over the last W samples whose
    measurement was accepted; a forecast made before two measurements were accepted (a
    standstill guess) is not scored; (K, L)."""
    K = measured.shape[0]
    informed = np.cumsum(accepted) >= 2
    rows, out = [], np.zeros((K, L))
    for k in range(K):
        if accepted[k]:
            rows.append([np.linalg.norm(forecasts[k - j, j - 1] - measured[k])
                         if k - j >= 0 and informed[k - j] else -np.inf for j in range(1, L + 1)])
        window = np.array(rows[-W:]) if rows else np.full((1, L), -np.inf)
        out[k] = np.maximum(window.max(axis=0), 0.0)
    return out


def brute_force_quantile(forecasts, measured, accepted, error, alpha, gain):
    """q_j = s_j e_j at every sample by the adaptive rule written out: each scored lead-j error
    above the bound in force raises s_j by gain (1 - alpha), one within it lowers s_j by
    gain alpha, s_j >= 0 from 1, from the lead's second score on; e_j the window maximum after
    the sample (`error`, (K, L))."""
    K, L = error.shape
    informed = np.cumsum(accepted) >= 2
    s, q, out = np.ones(L), np.zeros(L), np.zeros((K, L))
    scored = np.zeros(L, bool)  # the first score of a lead calibrates, it is not a miss
    for k in range(K):
        for j in range(1, L + 1):
            if accepted[k] and k - j >= 0 and informed[k - j]:
                err = np.linalg.norm(forecasts[k - j, j - 1] - measured[k])
                if scored[j - 1]:
                    s[j - 1] = max(s[j - 1] + gain * (float(err > q[j - 1]) - alpha), 0.0)
                scored[j - 1] = True
        if accepted[k]:
            q = s * error[k]
        out[k] = q
    return out


@pytest.mark.parametrize("method", ["window", "rls"])
def test_error_estimate_equals_brute_force_from_the_history(obstacle_path, method):
    """e_j and the conformal bound q_j (vmapped over two motions, one with an abrupt turn)
    against their recomputation from the stored forecasts and measurements; missing (NaN) and
    outlying samples score nothing."""
    L, W = SCORED.error_horizon, SCORED.error_window
    smooth = np.array(obstacle_path[:40])
    turn = smooth.copy()
    turn[25:] += np.arange(15)[:, None] * np.array([0.02, -0.01, 0.0])
    for p in (smooth, turn):
        p[[7, 8, 30]] = np.nan
        p[18] += np.array([0.0, 0.0, 1.0])  # an outlier, rejected
    paths = jnp.asarray(np.stack([smooth, turn]))

    def go(path):
        def body(s, z):
            s = predictor.update(s, z)
            return s, (predictor.predict(s, L), s.error, s.samples, s.quantile)

        init = predictor.init(SCORED.replace(method=method), jax.random.PRNGKey(0))
        return jax.lax.scan(body, init, path)[1]

    forecasts, error, samples, quantile = jax.tree.map(np.asarray,
                                                       compiler.jit(jax.vmap(go))(paths))
    assert np.all(np.isfinite(error)) and np.all(np.isfinite(quantile))
    for b in range(2):
        accepted = np.diff(samples[b], prepend=0) > 0
        assert accepted.sum() == 40 - 4  # three missing, one outlier
        expected = brute_force_error(forecasts[b], np.asarray(paths[b]), accepted, L, W)
        np.testing.assert_allclose(error[b], expected, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(
            quantile[b], brute_force_quantile(forecasts[b], np.asarray(paths[b]), accepted,
                                              expected, float(SCORED.miscoverage),
                                              float(SCORED.quantile_gain)),
            rtol=1e-10, atol=1e-15)
    # the turn shows: lead j scores it j samples later, and the window forgets it after W
    # accepted samples (row 26 leaves at 33: 30 was missing)
    assert error[1, 26, 0] > 0.02 > 10 * error[0, 26, 0]
    assert error[1, 28, 2] > 0.06 > error[1, 27, 2]
    assert error[1, 33, 0] < 0.5 * error[1, 32, 0]
    # after the turn's first miss the bound inflates e_j, which holds the turn's error
    assert quantile[1, 26, 0] > error[1, 26, 0] and np.all(quantile >= 0)


@pytest.mark.parametrize("kind", ["cv", "mlp"])
def test_a_measurement_after_a_gap_spreads_the_gap_s_error_over_it(kind):
    """An object held still, then moving at a constant step while unseen for 4 samples: the
    history extrapolated through the gap held it still, and the first measurement after it,
    0.4 m from both extrapolations (beyond the 0.25-m gate, which the missing samples widen),
    is accepted and its error spread over the gap's imputed rows: here the line from the last
    measurement, its step the gap's mean per sample (shifted in, the whole gap's displacement
    would read as one sample's step)."""
    cfg = predictor.PredictorConfig(kind=kind, window=20)
    s = predictor.init(cfg, jax.random.PRNGKey(0))
    still, step = jnp.array([0.3, 0.2, 0.1]), jnp.array([0.08, 0.0, 0.0])
    for _ in range(6):
        s = update(s, still)
    for _ in range(4):
        s = update(s, jnp.full(3, jnp.nan))
    assert int(s.unseen) == 4 and float(s.largest_step) == 0.0
    z = still + 5 * step
    s = update(s, z)
    assert int(s.rejected) == 0 and int(s.unseen) == 0
    np.testing.assert_allclose(s.history, jnp.stack([z, z - step, z - 2 * step]), atol=1e-12)
    assert float(s.largest_step) == pytest.approx(float(jnp.linalg.norm(step)), rel=1e-12)
    if kind == "cv":
        line = np.asarray(z) + np.arange(1.0, 4.0)[:, None] * np.asarray(step)
        np.testing.assert_allclose(predictor.predict(s, 3), line, atol=1e-12)
    # without missing samples the same jump is an outlier
    seen = predictor.init(cfg, jax.random.PRNGKey(0))
    for _ in range(6):
        seen = update(seen, still)
    assert int(update(seen, z).rejected) == 1
    # an error within the steps the object was seen to make is the model's: its imputation
    # is kept (an accelerating object, steps of 10-15 cm, one sample missing)
    curve = [jnp.array([0.1 * k, 0.01 * k * k, 0.0]) for k in range(7)]
    s = predictor.init(cfg, jax.random.PRNGKey(0))
    for p in curve[:5]:
        s = update(s, p)
    s = update(s, jnp.full(3, jnp.nan))
    after = update(s, curve[6])
    assert 0 < float(jnp.linalg.norm(curve[6] - predictor.one_step(s))) < float(s.largest_step)
    np.testing.assert_array_equal(after.history, jnp.stack([curve[6], *s.history[:2]]))


def test_fallback_forecasts_by_constant_velocity_while_its_errors_are_the_smaller(
        obstacle_path):
    """With `fallback`, each sample's forecast is the network's or constant velocity's,
    whichever has the smaller sum over leads of its own e_j, recomputed here by brute force
    from the network's forecasts (the same weights as a predictor without it: no sample is
    missing or rejected) and the extrapolations, on a motion with an abrupt turn."""
    L, W = SCORED.error_horizon, SCORED.error_window
    turn = np.array(obstacle_path[:60])
    turn[30:] += np.arange(30)[:, None] * np.array([0.02, -0.01, 0.0])

    def go(cfg):
        def body(s, z):
            s = predictor.update(s, z)
            return s, (predictor.predict(s, L), predictor.extrapolated(s.history, L), s.use_cv)

        return jax.lax.scan(body, predictor.init(cfg, jax.random.PRNGKey(0)), jnp.asarray(turn))[1]

    given, cv, use_cv = map(np.asarray, compiler.jit(go)(SCORED.replace(fallback=True)))
    network, _, _ = map(np.asarray, compiler.jit(go)(SCORED))
    accepted = np.ones(len(turn), bool)
    e_net, e_cv = (brute_force_error(f, turn, accepted, L, W) for f in (network, cv))
    expected = e_cv.sum(1) < e_net.sum(1)
    np.testing.assert_array_equal(use_cv, expected)
    np.testing.assert_allclose(given, np.where(expected[:, None, None], cv, network), atol=1e-12)
    # the network wins on the smooth part once trained, constant velocity after the turn
    # the network wins on the smooth part once trained; after the turn (from sample 31 on in
    # e_j) constant velocity's errors leave the window after W samples, the network's only
    # once it has learnt the new motion, and it wins again
    assert not expected[20:38].any() and expected[38:50].all() and not expected[-3:].any()

@pytest.mark.parametrize("field,value", [("window", 0), ("kind", "rnn"), ("damping", -1.0),
                                         ("outlier_gate", float("nan")), ("error_horizon", -1),
                                         ("error_window", 0), ("method", "kalman"),
                                         ("forgetting", 1.5), ("forgetting", 0.0),
                                         ("process_noise", -1.0), ("prior_variance", 0.0),
                                         ("noise_variance", float("inf")),
                                         ("miscoverage", 1.0), ("miscoverage", 0.0),
                                         ("quantile_gain", 0.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        predictor.PredictorConfig(**{field: value})


# --- recursive least squares (method="rls") -------------------------------------------------------

def flat_jacobian(weights, x):
    values, unravel = jax.flatten_util.ravel_pytree(weights)
    return jax.jacfwd(lambda th: predictor.mlp(unravel(th), x))(values)


def test_output_jacobian_equals_autodiff():
    key = jax.random.split(jax.random.PRNGKey(2), 5)
    w = predictor.MLP(*(jax.random.normal(k, shape) for k, shape in
                        zip(key, [(10, 9), (10,), (3, 10), (3,)], strict=False)))
    x = jax.random.normal(key[4], (9,))
    y, J = predictor.output_jacobian(w, x)
    assert J.shape == (3, RLS.weight_count) == (3, 133)
    np.testing.assert_allclose(y, predictor.mlp(w, x), rtol=1e-14)
    np.testing.assert_allclose(J, flat_jacobian(w, x), rtol=1e-13, atol=1e-15)


def textbook_ekf(state, x, y):
    """Reference (float64, NumPy): the extended-Kalman update as textbooks write it, with
    the forgetting, the process noise and the variance cap written densely, the gain by a
    general inverse and the short covariance form P- - K S K^T."""
    cfg = state.config
    values, unravel = jax.flatten_util.ravel_pytree(state.weights)
    lam, q, p0, r = (float(v) for v in (cfg.forgetting, cfg.process_noise, cfg.prior_variance,
                                       cfg.noise_variance))
    P = np.asarray(state.covariance) / lam + q * np.eye(values.size)
    D = np.diag(np.sqrt(np.minimum(1.0, p0 / np.diag(P))))
    P = D @ P @ D
    J = np.asarray(flat_jacobian(state.weights, x))
    S = J @ P @ J.T + r * np.eye(3)
    K = P @ J.T @ np.linalg.inv(S)
    e = np.asarray(y) - np.asarray(predictor.mlp(state.weights, x))
    return np.asarray(values) + K @ e, P - K @ S @ K.T


@pytest.mark.parametrize("variance_cap", [False, True])
def test_rls_step_equals_textbook_update(obstacle_path, variance_cap):
    """On a state after 30 samples of the paper obstacle (a covariance shaped by the motion):
    with the defaults, where forgetting and process noise take the weights the motion does
    not excite to the variance cap, and without either, where no variance grows."""
    cfg = RLS if variance_cap else RLS.replace(forgetting=jnp.asarray(1.0),
                                               process_noise=jnp.asarray(0.0))
    s = compiler.jit(jax.lax.fori_loop, static_argnums=(0, 1, 2))(
        0, 30, lambda k, s: predictor.update(s, obstacle_path[k]), predictor.init(cfg, KEY))
    Pm = np.asarray(s.covariance) / float(cfg.forgetting) + float(cfg.process_noise)
    assert (np.diag(Pm) > float(cfg.prior_variance)).any() == variance_cap
    x = predictor.features(cfg, s.history, s.origin)
    y = predictor.target(cfg, s.history, obstacle_path[30])
    got = predictor.rls_step(s, x, y)
    w_ref, P_ref = textbook_ekf(s, x, y)
    w_got = jax.flatten_util.ravel_pytree(got.weights)[0]
    assert float(np.max(np.abs(w_ref - jax.flatten_util.ravel_pytree(s.weights)[0]))) > 1e-4
    np.testing.assert_allclose(w_got, w_ref, rtol=0, atol=1e-9 * np.max(np.abs(w_ref)))
    np.testing.assert_allclose(got.covariance, P_ref, rtol=0, atol=1e-9 * np.max(np.abs(P_ref)))
    np.testing.assert_array_equal(got.covariance, got.covariance.T)  # symmetric by construction
    # `ok` false, or a non-finite pair: nothing changes
    for kept in (predictor.rls_step(s, x, y, jnp.asarray(False)),
                 predictor.rls_step(s, x.at[0].set(jnp.nan), y)):
        np.testing.assert_array_equal(kept.covariance, s.covariance)
        np.testing.assert_array_equal(jax.flatten_util.ravel_pytree(kept.weights)[0],
                                      jax.flatten_util.ravel_pytree(s.weights)[0])


def test_rls_does_not_learn_a_one_off_jump_but_learns_a_lasting_one():
    """A pair whose one-step error is beyond `innovation_gate` noise deviations leaves the
    weights and covariance alone, `outlier_patience - 1` times in a row; the next is learned."""
    s = predictor.init(RLS, KEY)
    x = jnp.linspace(-1, 1, 9)
    big = jnp.array([0.0, 0.0, 1.01 * float(RLS.innovation_gate)])  # scaled, beyond the gate
    for i in range(int(RLS.outlier_patience) - 1):
        got = predictor.rls_step(s, x, big)
        np.testing.assert_array_equal(got.covariance, s.covariance)
        assert int(got.gated) == i + 1
        s = s._replace(**got._asdict())
    got = predictor.rls_step(s, x, big)
    assert int(got.gated) == 0 and float(jnp.abs(got.weights.b2[2])) > 0
    small = predictor.rls_step(s._replace(gated=jnp.asarray(1, jnp.int32)), x, 0.5 * big)
    assert int(small.gated) == 0 and float(jnp.abs(small.weights.b2[2])) > 0


def test_rls_resets_an_indefinite_covariance():
    """Covariances that rounding has made indefinite, as the reset can see them: one with a
    negative diagonal entry, one whose update makes one (a 2 x 2 block with a small variance
    and a large covariance). The check sees only the diagonal: milder indefinite blocks pass
    it (docs/predictor.md), so definiteness rests on the update's form, tested below."""
    s = predictor.init(RLS, KEY)
    s = s._replace(weights=s.weights._replace(W2=jnp.ones((3, 10))))  # every weight has a say
    x, y = jnp.linspace(-1, 1, 9), jnp.ones(3)
    negative = s.covariance.at[5, 5].set(-1.0)
    block = s.covariance.at[5, 5].set(1e-6).at[5, 6].set(5e3).at[6, 5].set(5e3)
    for bad in (negative, block):
        got = predictor.rls_step(s._replace(covariance=bad), x, y)
        np.testing.assert_array_equal(got.covariance, RLS.prior_variance * np.eye(133))


KEY = jax.random.PRNGKey(0)
LONG = 20_000  # float32 updates


def test_rls_covariance_stays_definite_and_bounded_over_20000_float32_updates():
    """A 10,000-s motion of the eq. (9) family with dropouts and outliers, float32: the
    covariance every 1,000 updates is finite, exactly symmetric, positive definite (smallest
    eigenvalue, in float64, above zero) and within the variance cap, and the predictor still
    predicts at the end."""
    _, eq9, phase = scenarios.random_scenes(3, 1, 30.0)
    t = scenarios.sample_times(LONG + HORIZON + 1, T)
    path = np.asarray(jax.vmap(lambda tt: scenarios.eq9_family(tt, eq9[0], phase[0]))(t))
    rng = np.random.default_rng(0)
    meas = path.copy()
    meas[rng.choice(LONG, 400, replace=False)] = np.nan  # dropouts
    meas[rng.choice(LONG, 100, replace=False)] += 0.5  # outliers
    meas = jnp.asarray(meas, jnp.float32)

    def chunk(s, start):
        s = jax.lax.fori_loop(start, start + 1000, lambda k, s: predictor.update(s, meas[k]), s)
        return s, s.covariance

    init = predictor.init(RLS, KEY, jnp.float32)
    # optimised as a user's program: 20,000 updates run 5x longer unoptimised (tests/conftest.py)
    s, Ps = optimised(lambda s: jax.lax.scan(chunk, s, jnp.arange(0, LONG, 1000)))(init)
    Ps = np.asarray(Ps)
    assert Ps.dtype == np.float32 and np.all(np.isfinite(Ps))
    np.testing.assert_array_equal(Ps, np.swapaxes(Ps, 1, 2))
    smallest = np.linalg.eigvalsh(Ps.astype(np.float64))[:, 0]
    assert np.all(smallest > 0), smallest
    assert np.all(np.diagonal(Ps, axis1=1, axis2=2) <= float(RLS.prior_variance) * (1 + 1e-6))
    pred = np.asarray(predictor.predict(s, HORIZON))
    truth = path[LONG:LONG + HORIZON]
    assert np.max(np.linalg.norm(pred - truth, axis=1)) < 0.01  # 1 cm over the 5 samples


def test_structured_step_s_derivatives_equal_the_dense_step_s(obstacle_path):
    """The structured step differentiates by rules of its own for its Gram product and solves
    (one product per tangent, docs/predictor.md): its derivatives in the window's pairs and the
    weights, forward and reverse, equal autodiff's of the dense step (`jnp.linalg.solve`)."""
    s = bookkept(CFG, obstacle_path, 60)._replace(damping=jnp.asarray(1e-2))
    args = (s.inputs, s.targets, s.weights)

    def of_pairs_and_weights(step):
        return lambda *a: flat(step(s._replace(inputs=a[0], targets=a[1], weights=a[2])))

    structured, reference = (of_pairs_and_weights(f) for f in (
        predictor.lm_increment, lambda state: dense_lm_step(state, return_step=True)[1]))
    r = np.random.default_rng(5)
    tangents = jax.tree.map(lambda x: jnp.asarray(r.normal(size=np.shape(x))), args)
    cotangent = jnp.asarray(r.normal(size=flat(s.weights).shape))

    def both_modes(f):
        return jax.jvp(f, args, tangents)[1], jax.vjp(f, *args)[1](cotangent)

    got, want = (compiler.jit(lambda f=f: both_modes(f))() for f in (structured, reference))
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        size = float(jnp.max(jnp.abs(w)))
        assert size > 1e-6
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-6 * size)


@METHODS
def test_forecast_derivative_equals_central_differences(obstacle_path, cfg):
    """The closed loop differentiates through the online training: d(forecast)/d(motion
    amplitude) after 30 updates, by `jax.grad`, against central differences (float64)."""
    def forecast(scale):
        path = obstacle_path[:30] * scale
        s = jax.lax.fori_loop(0, 30, lambda k, s: predictor.update(s, path[k]),
                              predictor.init(cfg, KEY))
        return jnp.sum(predictor.predict(s, HORIZON)[-1])

    g = float(compiler.jit(jax.grad(forecast))(1.0))
    h = 1e-5  # central differences' truncation (~h^2) and round-off (~1e-10 / h) both < 1e-5
    value = compiler.jit(forecast)
    fd = (float(value(1.0 + h)) - float(value(1.0 - h))) / (2 * h)
    assert np.isfinite(g)
    np.testing.assert_allclose(g, fd, rtol=1e-5)
