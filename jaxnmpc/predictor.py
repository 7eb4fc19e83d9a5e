"""Online neural predictor of a moving point (paper Sec. 4), with the baselines a user would try.

An MLP 9-10-3 maps the object's last three positions to the next one, trained online at every
sample by one of two updates (`PredictorConfig.method`):
- "window" (default): the newest input-output pair enters a sliding window of the last N pairs
  (a ring buffer with a validity mask, so the first samples, with fewer than N pairs, jit and
  vmap like the rest) and a fixed number of Levenberg-Marquardt steps minimise the window's sum
  of squared one-step errors, warm-started from the previous weights;
- "rls": one recursive least-squares (extended-Kalman) update of all weights and of their
  covariance, with forgetting, a rank-3 correction and no window (`rls_step`).
Multi-step predictions feed the network's outputs back as inputs. With `error_horizon = L > 0`
the predictor also scores itself: each sample it compares what it predicted j samples ago with
what it now measures, j = 1..L, and keeps the largest such error of the last `error_window`
scored samples as its error estimate e_j (`state.error`). Equations: docs/predictor.md.

API (`config` travels inside the state, so callers pass the state alone):
    state = init(config, key)
    state = update(state, measurement)      # (3,), NaN / inf = missing
    path = predict(state, horizon)          # (horizon, 3)
    state.error                             # (L,) e_j [m], j = 1..L
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp

from jaxnmpc._pytree import pytree_dataclass
from jaxnmpc._validate import as_array, check, check_int, concrete

Kind = Literal["mlp", "cv", "ca"]
Scaling = Literal["increment", "plain"]
Method = Literal["window", "rls"]
OUTPUTS = 3  # the network predicts a position
TINY = 1e-30  # guards a division by a norm that may be zero


@pytree_dataclass
class PredictorConfig:
    """Predictor settings. Shapes and loop counts are static; the numbers are traced leaves.

    Attributes:
      kind: "mlp" (the paper's network), "cv" or "ca" (constant velocity / acceleration).
      method: how the network is trained online: "rls", a recursive Gauss-Newton
        (extended-Kalman) update of all weights per sample with a covariance and a forgetting
        factor; "window", Levenberg-Marquardt on a sliding window of the last N pairs.
      window: N, the number of input-output pairs in the training window (paper: 100); used by
        "window" only ("rls" forgets with `forgetting` instead).
      hidden: hidden tanh neurons (paper: 10).
      iterations: Levenberg-Marquardt steps per sample ("window").
      scaling: "increment": inputs are the centred position, the last step and the last change
        of step, the output is the next change of step (the network corrects constant-velocity
        extrapolation); "plain": the paper's raw coordinates in and out.
      position_scale: [m] scale of positions in the inputs.
      step_scale: [m] scale of one sample's displacement in the inputs.
      output_scale: [m] scale of the output (change of step, or position when plain), and of
        the last change of step in the inputs.
      damping: initial Levenberg-Marquardt damping (adapted from the measured loss decrease).
      init_scale: standard deviation of the initial input weights, times 1/sqrt(9).
      outlier_gate: [m] a measurement farther than this from the one-step prediction is rejected
        as an outlier, unless `outlier_patience` in a row were (then the object really moved).
      outlier_patience: consecutive rejections after which a measurement is accepted anyway.
      error_horizon: L, the lead times j = 1..L at which the predictor scores its own
        predictions (0: no scoring). The controller raises it to its N_p.
      error_window: W, the scored samples over which e_j is the maximum error.
      forgetting: "rls": the factor by which old samples are discounted each update (a window
        of N samples corresponds to about 1 - 1/N).
      process_noise: "rls": the variance q added to each weight's per update (a random walk of
        the weights, P <- P / lambda + q I): the other way to keep the gain from vanishing.
      prior_variance: "rls": the initial covariance of each weight, P_0 = prior_variance I, and
        the cap on each weight's variance that keeps P bounded (docs/predictor.md).
      noise_variance: "rls": the variance of each scaled output's one-step error, R.
      innovation_gate: "rls": a pair whose one-step error exceeds this many standard
        deviations sqrt(R) is not learned from (an abrupt turn's single change of step would
        throw the weights far), unless `outlier_patience` pairs in a row were.
    """

    kind: str = "mlp"
    method: str = "window"
    window: int = 100
    hidden: int = 10
    iterations: int = 2
    scaling: str = "increment"
    position_scale: jax.Array = 0.5
    step_scale: jax.Array = 0.02
    output_scale: jax.Array = 0.002
    damping: jax.Array = 1e-2
    init_scale: jax.Array = 0.25
    outlier_gate: jax.Array = 0.25
    outlier_patience: jax.Array = 3
    error_horizon: int = 0
    error_window: int = 20
    forgetting: jax.Array = 0.99
    process_noise: jax.Array = 1.0
    prior_variance: jax.Array = 1e4
    noise_variance: jax.Array = 1.0
    innovation_gate: jax.Array = 5.0

    def __post_init__(self):
        if self.kind not in ("mlp", "cv", "ca"):
            raise ValueError(f"PredictorConfig.kind: expected 'mlp', 'cv' or 'ca', "
                             f"got {self.kind!r}")
        if self.method not in ("window", "rls"):
            raise ValueError(f"PredictorConfig.method: expected 'window' or 'rls', "
                             f"got {self.method!r}")
        if self.scaling not in ("increment", "plain"):
            raise ValueError(f"PredictorConfig.scaling: expected 'increment' or 'plain', "
                             f"got {self.scaling!r}")
        for name in ("window", "hidden", "iterations", "error_horizon", "error_window"):
            check_int(f"PredictorConfig.{name}", getattr(self, name),
                      0 if name in ("iterations", "error_horizon") else 1)
        for name in ("position_scale", "step_scale", "output_scale", "damping", "init_scale",
                     "outlier_gate", "outlier_patience", "forgetting", "prior_variance",
                     "noise_variance", "innovation_gate"):
            object.__setattr__(self, name, as_array(getattr(self, name)))
            check(f"PredictorConfig.{name}", getattr(self, name), shape=(), positive=True)
        object.__setattr__(self, "process_noise", as_array(self.process_noise))
        check("PredictorConfig.process_noise", self.process_noise, shape=(), nonnegative=True)
        factor = concrete(self.forgetting)  # None while traced
        if factor is not None and not factor <= 1.0:
            raise ValueError(f"PredictorConfig.forgetting: expected a factor in (0, 1], "
                             f"got {float(factor)}")

    @property
    def weight_count(self) -> int:
        """n, the number of network weights: H (9 + 1) + 3 (H + 1) (133 for the paper's)."""
        return self.hidden * 10 + OUTPUTS * (self.hidden + 1)

    @property
    def window_size(self) -> int:
        """The ring buffer's length: N for "window", 0 for "rls" (which keeps no pairs) and for
        the baselines."""
        return self.window if self.kind == "mlp" and self.method == "window" else 0

    @property
    def covariance_size(self) -> int:
        """The covariance's side: n for "rls", 0 for "window" (and for the baselines)."""
        return self.weight_count if self.kind == "mlp" and self.method == "rls" else 0

    @classmethod
    def paper(cls, **overrides) -> PredictorConfig:
        """N = 100, 9-10-3, with this project's scaling (docs/predictor.md)."""
        return cls(**overrides)


class MLP(NamedTuple):
    W1: jax.Array  # (H, 9)
    b1: jax.Array  # (H,)
    W2: jax.Array  # (3, H)
    b2: jax.Array  # (3,)


class PredictorState(NamedTuple):
    config: PredictorConfig
    weights: MLP
    history: jax.Array  # (3, 3) last three positions, newest first (imputed when missing)
    real: jax.Array  # (3,) bool, whether each history row was measured (not imputed)
    origin: jax.Array  # (3,) first measurement, the centre of the scaled inputs
    inputs: jax.Array  # (N, 9) ring buffer of scaled inputs (N = 0 for "rls")
    targets: jax.Array  # (N, 3) ring buffer of scaled outputs
    valid: jax.Array  # (N,) bool
    head: jax.Array  # () int32, next ring slot
    damping: jax.Array  # () current Levenberg-Marquardt damping ("window")
    covariance: jax.Array  # (n, n) covariance P of the flattened weights ("rls"; (0, 0) else)
    gated: jax.Array  # () int32 consecutive pairs beyond the innovation gate, not learned from
    loss: jax.Array  # () "window": the window's loss after the last update; "rls": half the
    #                  squared scaled one-step error of the last pair, before its update
    samples: jax.Array  # () int32 measurements accepted
    skipped: jax.Array  # () int32 measurements skipped as missing (NaN / inf)
    rejected: jax.Array  # () int32 measurements rejected as outliers
    streak: jax.Array  # () int32 consecutive rejections
    # self-scoring (L = error_horizon, W = error_window; docs/predictor.md)
    forecasts: jax.Array  # (L, L, 3) predictions made i + 1 updates ago: [i, j] = position j + 1
    #                       samples after the update that made it (row 0 the newest)
    forecast_valid: jax.Array  # (L,) bool, row i is to be scored (made from an informed history)
    informed: jax.Array  # () bool, the history holds two measured positions since the last
    #                      (re)start (before that a forecast is a standstill guess)
    errors: jax.Array  # (W, L) ring buffer of scored errors |forecast - measurement| [m], by lead
    error_valid: jax.Array  # (W, L) bool
    error_head: jax.Array  # () int32, next ring row
    error: jax.Array  # (L,) e_j: max of the valid errors of lead j in the ring, 0 if none [m]


def init(config: PredictorConfig, key: jax.Array, dtype=None) -> PredictorState:
    """Fresh predictor: small random input weights, zero output weights (so an "increment" MLP
    starts as constant-velocity extrapolation)."""
    dtype = dtype or jnp.result_type(float)
    config = jax.tree.map(lambda x: jnp.asarray(x, dtype), config)  # one precision throughout
    H, N, n = config.hidden, config.window_size, config.covariance_size
    L, W = config.error_horizon, config.error_window
    W1 = config.init_scale / 3.0 * jax.random.normal(key, (H, 9), dtype)
    weights = MLP(W1, jnp.zeros(H, dtype), jnp.zeros((3, H), dtype), jnp.zeros(3, dtype))
    zi = jnp.zeros((), jnp.int32)
    return PredictorState(
        config=config, weights=weights, history=jnp.zeros((3, 3), dtype),
        real=jnp.zeros(3, bool), origin=jnp.zeros(3, dtype), inputs=jnp.zeros((N, 9), dtype),
        targets=jnp.zeros((N, 3), dtype), valid=jnp.zeros(N, bool), head=zi,
        damping=jnp.asarray(config.damping, dtype),
        covariance=config.prior_variance * jnp.eye(n, dtype=dtype), gated=zi,
        loss=jnp.zeros((), dtype), samples=zi,
        skipped=zi, rejected=zi, streak=zi, forecasts=jnp.zeros((L, L, 3), dtype),
        forecast_valid=jnp.zeros(L, bool), informed=jnp.zeros((), bool),
        errors=jnp.zeros((W, L), dtype), error_valid=jnp.zeros((W, L), bool), error_head=zi,
        error=jnp.zeros(L, dtype))


def error_estimate(errors: jax.Array, valid: jax.Array) -> jax.Array:
    """e_j from the ring of scored errors (W, L) and its mask: the largest valid error of each
    lead time, 0 where none is valid; (L,)."""
    return jnp.max(jnp.where(valid, errors, 0.0), axis=0, initial=0.0)


def _score(state: PredictorState, measurement: jax.Array, accept: jax.Array) -> PredictorState:
    """Score the stored forecasts of this sample against its accepted measurement (3,): the
    forecast made j updates ago for j samples ahead is forecasts[j - 1, j - 1]. A missing or
    rejected measurement scores nothing (the ring and e_j stay as they were)."""
    cfg = state.config
    lead = jnp.arange(cfg.error_horizon)
    err = jnp.linalg.norm(state.forecasts[lead, lead] - measurement[None, :], axis=-1)  # (L,)
    ok = state.forecast_valid & jnp.isfinite(err)
    row = state.error_head
    errors = jnp.where(accept, state.errors.at[row].set(jnp.where(ok, err, 0.0)), state.errors)
    valid = jnp.where(accept, state.error_valid.at[row].set(ok), state.error_valid)
    return state._replace(
        errors=errors, error_valid=valid,
        error_head=jnp.where(accept, (row + 1) % cfg.error_window, row),
        error=error_estimate(errors, valid))


def _remember(state: PredictorState) -> PredictorState:
    """Push the forecast of the updated state (what a controller is given this sample), to be
    scored if it was made from an informed history."""
    path = predict(state, state.config.error_horizon)
    return state._replace(
        forecasts=jnp.concatenate([path[None], state.forecasts[:-1]]),
        forecast_valid=jnp.concatenate([state.informed[None], state.forecast_valid[:-1]]))


def reset(state: PredictorState, key: jax.Array) -> PredictorState:
    """Fresh weights, damping and covariance, keeping the window and the history."""
    fresh = init(state.config, key, state.history.dtype)
    return state._replace(weights=fresh.weights, damping=fresh.damping,
                          covariance=fresh.covariance)


def _mlp(w: MLP, x: jax.Array) -> jax.Array:
    """(9,) -> (3,)."""
    return w.W2 @ jnp.tanh(w.W1 @ x + w.b1) + w.b2


def _features(config: PredictorConfig, history: jax.Array, origin: jax.Array) -> jax.Array:
    """Scaled network input from three positions, newest first: (3, 3) -> (9,)."""
    if config.scaling == "plain":
        return history.reshape(-1)
    p0, p1, p2 = history
    # the last change of step in the output's units: the same information as the previous step,
    # but an input of the target's own size, which conditions both fits (docs/predictor.md)
    return jnp.concatenate([(p0 - origin) / config.position_scale,
                            (p0 - p1) / config.step_scale,
                            (p0 - 2 * p1 + p2) / config.output_scale])


def _target(config: PredictorConfig, history: jax.Array, nxt: jax.Array) -> jax.Array:
    """Scaled network output for the next position `nxt` (3,)."""
    if config.scaling == "plain":
        return nxt
    return (nxt - 2 * history[0] + history[1]) / config.output_scale


def _decode(config: PredictorConfig, history: jax.Array, out: jax.Array) -> jax.Array:
    if config.scaling == "plain":
        return out
    return 2 * history[0] - history[1] + config.output_scale * out


def one_step(state: PredictorState, history: jax.Array | None = None) -> jax.Array:
    """Prediction of the next position from a (3, 3) history (default: the state's): (3,)."""
    cfg = state.config
    h = state.history if history is None else history
    if cfg.kind == "cv":
        return 2 * h[0] - h[1]
    if cfg.kind == "ca":
        return 3 * h[0] - 3 * h[1] + h[2]
    return _decode(cfg, h, _mlp(state.weights, _features(cfg, h, state.origin)))


def predict(state: PredictorState, horizon: int) -> jax.Array:
    """Recursive multi-step prediction, outputs fed back as inputs: (horizon, 3)."""

    def body(h, _):
        nxt = one_step(state, h)
        return jnp.concatenate([nxt[None], h[:2]]), nxt

    return jax.lax.scan(body, state.history, None, length=horizon)[1]


def window_loss(weights: MLP, state: PredictorState) -> jax.Array:
    """Half the sum of squared scaled one-step errors over the valid window pairs."""
    r = window_residuals(weights, state)
    return 0.5 * jnp.sum(r * r)


def window_residuals(weights: MLP, state: PredictorState) -> jax.Array:
    """Masked one-step errors of the window, flattened pair-major: (3N,)."""
    return _forward(weights, state.inputs, state.targets, state.valid)[1].reshape(-1)


def _forward(w: MLP, X: jax.Array, Y: jax.Array, valid: jax.Array):
    """Hidden activations (N, H) and masked residuals (N, 3) of the window pairs X (N, 9) -> Y."""
    h = jnp.tanh(X @ w.W1.T + w.b1[None, :])
    return h, jnp.where(valid[:, None], h @ w.W2.T + w.b2[None, :] - Y, 0.0)


class _Fit(NamedTuple):
    """Carry of the Levenberg-Marquardt iterations of one update. The hidden activations and
    residuals at `weights` come from the previous step's trial, so each step runs one forward
    pass of the window, not two."""

    weights: MLP
    damping: jax.Array  # () Levenberg-Marquardt damping
    loss: jax.Array  # () window loss at `weights`
    hidden: jax.Array  # (N, H) tanh activations at `weights`
    residuals: jax.Array  # (N, 3) masked one-step errors at `weights`


def _fit(state: PredictorState) -> _Fit:
    h, r = _forward(state.weights, state.inputs, state.targets, state.valid)
    return _Fit(state.weights, state.damping, 0.5 * jnp.sum(r * r), h, r)


def _lm_solve(fit: _Fit, X: jax.Array, valid: jax.Array):
    """The Levenberg-Marquardt step (J^T J + lambda (diag(J^T J) + I)) dw = -J^T r, solved
    exactly without forming J, from the structure of the network (docs/predictor.md).

    With x~ = [x, 1] (10,), h~ = [h, 1] (H + 1,), d = 1 - h^2 and u = d (x) x~ (10 H,) per valid
    pair, the output weights [W2 | b2] see J^T J = I_3 (x) G with G = sum h~ h~^T (11 x 11), the
    hidden weights [W1 | b1] see (W2^T W2 (x) 1 1^T) o T with T = sum u u^T, and the coupling is
    W2[o, j] Q[(j, k), l] with Q = sum u h~^T. One Gram of z = [u, h~] gives T, Q and G at once.
    The output block, the same damped G for each of the 3 outputs, is eliminated (Schur
    complement), leaving a 10 H system for the hidden weights and one 11 x 11 system with
    10 H + 3 right-hand sides.

    Returns the step as MLP-shaped increments.
    """
    w, h, r = fit.weights, fit.hidden, fit.residuals
    N, H = h.shape
    n = 10 * H
    lam = fit.damping
    m = valid[:, None].astype(h.dtype)
    one = jnp.ones((N, 1), h.dtype)
    xt = jnp.concatenate([X, one], axis=1)  # (N, 10)
    u = ((m * (1 - h * h))[:, :, None] * xt[:, None, :]).reshape(N, n)
    z = jnp.concatenate([u, m * jnp.concatenate([h, one], axis=1)], axis=1)  # (N, n + H + 1)
    gram = z.T @ z
    T, Q, G = gram[:n, :n], gram[:n, n:], gram[n:, n:]
    zr = z.T @ r  # (n + H + 1, 3): the hidden gradient needs only the output weights' mixing
    g_hidden = (zr[:n].reshape(H, 10, 3) * w.W2.T[:, None, :]).sum(-1).reshape(n)
    g_out = zr[n:]  # (H + 1, 3)
    # Marquardt scaling uses the diagonal of the full J^T J, before the elimination
    G_lam = G + _diag(lam * (jnp.diagonal(G) + 1))
    K = _solve(G_lam, jnp.concatenate([Q.T, g_out], axis=1))  # (H + 1, n + 3)
    KQ, Kg = K[:, :n], K[:, n:]
    M = (w.W2.T @ w.W2)[:, None, :, None]  # (H, 1, H, 1): W2^T W2 (x) 1 1^T
    S = (M * (T - Q @ KQ).reshape(H, 10, H, 10)).reshape(n, n)
    S = S + _diag(lam * (jnp.diagonal(T) * jnp.repeat(jnp.diagonal(M[:, 0, :, 0]), 10) + 1))
    rhs = -g_hidden + ((Q @ Kg).reshape(H, 10, 3) * w.W2.T[:, None, :]).sum(-1).reshape(n)
    dh = _solve(S, rhs[:, None])[:, 0].reshape(H, 10)
    P = (KQ.reshape(H + 1, H, 10) * dh[None]).sum(-1).T  # (H, H + 1)
    do = -(Kg.T + w.W2 @ P)  # (3, H + 1)
    return MLP(dh[:, :9], dh[:, 9], do[:, :H], do[:, H])


def _diag(v: jax.Array) -> jax.Array:
    """(n,) -> (n, n) diagonal matrix, as one elementwise op (`jnp.diag` builds a conditional)."""
    return jnp.eye(v.shape[0], dtype=v.dtype) * v[None, :]


def _solve(A: jax.Array, B: jax.Array) -> jax.Array:
    """A^-1 B for a positive definite A (n, n) and B (n, k), by LU with partial pivoting.

    LU, not Cholesky: batched Cholesky on several CPU devices sharing the host's thread pool
    deadlocks in this XLA (docs/scaling.md). Called directly rather than via `jnp.linalg.solve`,
    whose wrapper adds a permutation loop and a custom linear solve of its own.
    """
    lu, _, perm = jax.lax.linalg.lu(A)
    y = jax.lax.linalg.triangular_solve(lu, B[perm], left_side=True, lower=True,
                                        unit_diagonal=True)
    return jax.lax.linalg.triangular_solve(lu, y, left_side=True, lower=False)


def _lm_iteration(fit: _Fit, X: jax.Array, Y: jax.Array, valid: jax.Array) -> _Fit:
    """One Levenberg-Marquardt step on the window; a step that does not lower the loss (or is not
    finite) is rejected, keeping the weights and raising the damping."""
    step = _lm_solve(fit, X, valid)
    trial = jax.tree.map(jnp.add, fit.weights, step)
    h, r = _forward(trial, X, Y, valid)
    new = 0.5 * jnp.sum(r * r)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(step)]))
    accept = jnp.isfinite(new) & (new < fit.loss) & finite
    lam = jnp.clip(jnp.where(accept, fit.damping / 3.0, fit.damping * 4.0), 1e-9, 1e6)
    kept = jax.tree.map(lambda a, b: jnp.where(accept, a, b),
                        _Fit(trial, lam, new, h, r), fit)
    return kept._replace(damping=lam)


def output_jacobian(w: MLP, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The network's output at x (9,) and its Jacobian in the flattened weights: (3,), (3, n).

    The weights are flattened as `jax.flatten_util.ravel_pytree` orders them: W1 row-major,
    b1, W2 row-major, b2. Written out from the network's structure (each output is linear in
    W2, b2; its derivative in W1 and b1 is W2[o, j] (1 - h_j^2) times [x, 1]), which is cheaper
    than 133 forward tangents and is checked against `jax.jacfwd` in the tests.
    """
    h = jnp.tanh(w.W1 @ x + w.b1)
    y = w.W2 @ h + w.b2
    H = h.shape[0]
    a = w.W2 * (1 - h * h)[None, :]  # (3, H): the outputs' derivatives in the hidden sums
    eye = jnp.eye(OUTPUTS, dtype=h.dtype)
    J = jnp.concatenate([(a[:, :, None] * x[None, None, :]).reshape(OUTPUTS, H * x.shape[0]), a,
                         (eye[:, :, None] * h[None, None, :]).reshape(OUTPUTS, OUTPUTS * H),
                         eye], axis=1)
    return y, J


def _inverse3(S: jax.Array) -> jax.Array:
    """Inverse of a symmetric positive definite 3 x 3 matrix by its cofactors: written out
    elementwise, so a batch of them vectorises instead of looping over LAPACK calls."""
    c00 = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
    c01 = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
    c02 = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
    c11 = S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]
    c12 = S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]
    c22 = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    det = S[0, 0] * c00 + S[0, 1] * c01 + S[0, 2] * c02
    adj = jnp.stack([jnp.stack([c00, c01, c02]), jnp.stack([c01, c11, c12]),
                     jnp.stack([c02, c12, c22])])
    return adj / det


class _Recursive(NamedTuple):
    """The fields one recursive least-squares update writes."""

    weights: MLP
    covariance: jax.Array  # (n, n)
    loss: jax.Array  # () half the squared scaled one-step error before the update
    gated: jax.Array  # () int32 pairs in a row not learned from (beyond the innovation gate)


def rls_step(state: PredictorState, x: jax.Array, y: jax.Array,
             ok: jax.Array = True) -> _Recursive:
    """One recursive Gauss-Newton (extended-Kalman) update of all n weights on the pair
    x (9,) -> y (3,), scaled; the state's weights, covariance and loss where `ok` is false, the
    update is not finite, or the pair's one-step error exceeds `innovation_gate` standard
    deviations of the noise (unless `outlier_patience` pairs in a row did). With forgetting
    factor lambda, process noise q, measurement noise R = r I_3 and
    D = diag(min(1, sqrt(p_0 / diag(P / lambda + q I)))):

        P- = D (P / lambda + q I) D      (each weight's variance capped at its prior's p_0)
        S = J P- J^T + R (3 x 3),  K = P- J^T S^-1 (n x 3),  w+ = w + K (y - f(w, x))
        P+ = (I - K J) P- (I - K J)^T + K R K^T = P- + sym(K (K S - 2 P- J^T)^T)

    reset to P_0 if rounding has left a diagonal entry <= 0. Joseph's form, not P- - K S K^T:
    S is ill-conditioned when P is large, and the error of K then enters only to second order
    (the short form lost definiteness within 25 float32 updates on random motions).

    O(n^2) work and a 3 x 3 inverse, no factorisation. Written for memory traffic, which is
    what a batch of 133 x 133 covariances is bound by: P is read once for P- J^T (D and the
    forgetting are applied to the vectors) and once by one elementwise pass that forms P+, the
    reset and the `ok` selection together; sym(.) is written as a difference of outer squares,
    so P+ is exactly symmetric without a transposed pass (docs/predictor.md).
    """
    cfg = state.config
    P0 = state.covariance
    flat, unravel = jax.flatten_util.ravel_pytree(state.weights)
    n = flat.shape[0]
    dtype = P0.dtype
    pred, J = output_jacobian(state.weights, x)
    diag = jnp.diagonal(P0) / cfg.forgetting + cfg.process_noise  # diag(P / lambda + q I)
    d = jnp.sqrt(jnp.minimum(1.0, cfg.prior_variance / jnp.maximum(diag, TINY)))
    # (3, n) rows throughout: J P- = (J D P D) / lambda + q J D^2, with J D P one row-times-
    # matrix product (P is symmetric), twice as fast here as P times the (n, 3) columns
    JD = J * d[None, :]
    JP = (JD @ P0) * d[None, :] / cfg.forgetting + cfg.process_noise * JD * d[None, :]
    S = JP @ J.T + cfg.noise_variance * jnp.eye(OUTPUTS, dtype=dtype)
    Kt = _inverse3(S) @ JP  # K^T
    Zt = S @ Kt - 2 * JP  # Z^T
    e = y - pred
    # a pair whose one-step error is far beyond the noise (an abrupt turn's one-off change of
    # step) is not learned from, unless `outlier_patience` such pairs came in a row
    far = jnp.sqrt(e @ e / cfg.noise_variance) > cfg.innovation_gate
    patience = cfg.outlier_patience
    skip = far & ((state.gated + 1).astype(jnp.result_type(patience)) < patience)
    gated = jnp.where(ok & skip, state.gated + 1, jnp.where(ok, 0, state.gated))
    ok = ok & ~skip
    ok = ok & jnp.all(jnp.isfinite(Kt)) & jnp.all(jnp.isfinite(Zt)) & jnp.all(jnp.isfinite(e))
    # an indefinite covariance shows a diagonal entry <= 0, before or after the update
    definite = (jnp.min(diag) > 0) & (jnp.min(d * d * diag + jnp.sum(Kt * Zt, axis=0)) > 0)
    # P+ = (c c^T) o P + diag(v) + sum_k (u_k u_k^T - w_k w_k^T), the three cases by vectors
    # alone, so that no loop-invariant n x n matrix (a reset value) is read each update:
    #   update: c = D / sqrt(lambda), v = q d^2, sum_k (...) = sym(K Z^T);
    #   reset: c = 0, v = p_0, u = w = 0;  keep (not ok): c = 1, v = 0, u = w = 0.
    run, reset = ok & definite, ok & ~definite
    c = jnp.where(run, d / jnp.sqrt(cfg.forgetting), jnp.where(reset, 0.0, 1.0))
    v = jnp.where(run, cfg.process_noise * d * d, jnp.where(reset, cfg.prior_variance, 0.0))
    # sym(K Z^T) = sum_k (u_k u_k^T - w_k w_k^T) with u, w = (a K_k +- Z_k / a) / 2 and
    # a^2 = |Z_k| / |K_k|: each element a difference of two products of the i-th and j-th entries
    # of one vector, so P+ stays exactly symmetric however the compiler fuses multiply-adds,
    # and the balance a keeps the two products from cancelling beyond the term's own size
    a = jnp.sqrt(jnp.linalg.norm(Zt, axis=1) / jnp.maximum(jnp.linalg.norm(Kt, axis=1), TINY))
    a = jnp.where(run & (a > 0), a, 1.0)[:, None]
    Kr = jnp.where(run, Kt, 0.0) * a
    Zr = jnp.where(run, Zt, 0.0) / a
    u, w = 0.5 * (Kr + Zr), 0.5 * (Kr - Zr)
    P = (c[:, None] * c[None, :]) * P0 + jnp.where(jnp.eye(n, dtype=bool), v[None, :], 0.0)
    for k in range(OUTPUTS):
        P = P + (u[k, :, None] * u[k, None, :] - w[k, :, None] * w[k, None, :])
    weights = unravel(jnp.where(ok, flat + e @ Kt, flat))
    return _Recursive(weights, P, jnp.where(ok, 0.5 * jnp.sum(e * e), state.loss),
                      gated.astype(state.gated.dtype))


def lm_increment(state: PredictorState) -> MLP:
    """The Levenberg-Marquardt step of the window at the state's weights and damping, as
    MLP-shaped increments, not applied (`lm_step` applies it when it lowers the loss)."""
    return _lm_solve(_fit(state), state.inputs, state.valid)


def lm_step(state: PredictorState) -> PredictorState:
    """One Levenberg-Marquardt step on the window; a step that does not lower the loss (or is not
    finite) is rejected, keeping the weights and raising the damping."""
    fit = _lm_iteration(_fit(state), state.inputs, state.targets, state.valid)
    return state._replace(weights=fit.weights, damping=fit.damping, loss=fit.loss)


def _kept(ok: jax.Array, new: dict, state: PredictorState) -> dict:
    """The state fields in `new` where `ok`, their old values elsewhere."""
    return {k: jax.tree.map(lambda a, b: jnp.where(ok, a, b), v, getattr(state, k))
            for k, v in new.items()}


def update(state: PredictorState, measurement: jax.Array) -> PredictorState:
    """Take one measurement (3,) [m]; NaN or inf means missing.

    A missing measurement, or an outlier (farther than `outlier_gate` from the one-step
    prediction), is skipped: the history rolls on with the model's prediction, the weights and the
    window are untouched, and a counter records it. A pair enters the window only when its three
    inputs and its target were all measured.
    """
    cfg = state.config
    measurement = jnp.asarray(measurement, state.history.dtype)
    first = state.samples == 0
    finite = jnp.all(jnp.isfinite(measurement))
    pred = one_step(state)
    safe_meas = jnp.where(finite, measurement, pred)
    jump = jnp.sqrt(jnp.sum((safe_meas - pred) ** 2))
    far = jump > cfg.outlier_gate
    patience = cfg.outlier_patience  # traced, so of the caller's dtype: compare in it
    streak = (state.streak + 1).astype(jnp.result_type(patience))
    outlier = finite & ~first & far & (streak < patience)
    accept = finite & ~outlier
    # After `outlier_patience` rejections in a row the object really moved: restart the history.
    restart = accept & (first | (state.streak > 0) & far)
    origin = jnp.where(first & accept, safe_meas, state.origin)

    # training pair: inputs from the current history, target = this measurement
    pair_ok = accept & ~restart & jnp.all(state.real)
    dtype = state.history.dtype
    x = _features(cfg, state.history, origin).astype(dtype)
    y = _target(cfg, state.history, safe_meas).astype(dtype)
    slot = state.head
    inputs, targets, valid, head = state.inputs, state.targets, state.valid, state.head
    if cfg.window_size:
        inputs = jnp.where(pair_ok, inputs.at[slot].set(x), inputs)
        targets = jnp.where(pair_ok, targets.at[slot].set(y), targets)
        valid = jnp.where(pair_ok, valid.at[slot].set(True), valid)
        head = jnp.where(pair_ok, (slot + 1) % cfg.window, slot)

    new_row = jnp.where(accept, safe_meas, pred)
    shifted = jnp.concatenate([new_row[None], state.history[:2]])
    history = jnp.where(restart, jnp.broadcast_to(safe_meas, (3, 3)), shifted)
    real = jnp.where(restart, jnp.array([True, False, False]),
                     jnp.concatenate([accept[None], state.real[:2]]))
    if cfg.error_horizon:
        state = _score(state, safe_meas, accept)
    count = lambda flag: flag.astype(state.samples.dtype)  # noqa: E731
    state = state._replace(
        history=history, real=real, origin=origin, inputs=inputs, targets=targets, valid=valid,
        head=head, samples=state.samples + count(accept), skipped=state.skipped + count(~finite),
        rejected=state.rejected + count(outlier), streak=jnp.where(outlier, state.streak + 1, 0),
        informed=jnp.where(restart, False, state.informed | accept))
    if cfg.kind == "mlp" and cfg.method == "rls":
        state = state._replace(**rls_step(state, x, y, pair_ok)._asdict())
    elif cfg.kind == "mlp" and cfg.iterations > 0:
        fit = jax.lax.fori_loop(
            0, cfg.iterations, lambda _, f: _lm_iteration(f, inputs, targets, valid), _fit(state))
        state = state._replace(**_kept(pair_ok, {"weights": fit.weights, "damping": fit.damping,
                                                 "loss": fit.loss}, state))
    return _remember(state) if cfg.error_horizon else state
