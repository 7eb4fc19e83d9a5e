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
scored samples as its error estimate e_j (`state.error`), and an online conformal bound q_j
on the next such error at level 1 - alpha (`state.quantile`: e_j inflated by a factor that
adaptive conformal inference adapts). With `fallback` it also scores constant-velocity
extrapolation, and forecasts by it while its errors are the smaller. Equations:
docs/predictor.md, docs/conformal.md.

Here: the settings, the state and the sample's bookkeeping (history, outliers, the training
pair, self-scoring). `network` holds the MLP, its scaled inputs and its Jacobian; `window` the
sliding window's Levenberg-Marquardt fit; `recursive` the recursive least-squares fit.

API (`config` travels inside the state, so callers pass the state alone):
    state = init(config, key)
    state = update(state, measurement)      # (3,), NaN / inf = missing
    path = predict(state, horizon)          # (horizon, 3)
    state.error                             # (L,) e_j [m], j = 1..L
    state.quantile                          # (L,) q_j [m], the conformal bound of lead j
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc._pytree import leaf, pytree_dataclass, static
from jaxnmpc._validate import concrete
from jaxnmpc.geometry import safe_norm
from jaxnmpc.predictor.network import MLP, OUTPUTS, decode, features, mlp, output_jacobian, target
from jaxnmpc.predictor.recursive import rls_step
from jaxnmpc.predictor.window import (
    lm_increment,
    lm_iteration,
    lm_step,
    start_fit,
    window_loss,
    window_residuals,
)

__all__ = ["MLP", "PredictorConfig", "PredictorState", "conformal_step", "error_estimate",
           "extrapolated", "features", "init", "reach",
           "lm_increment", "lm_step", "mlp", "one_step", "output_jacobian", "predict", "reset",
           "rls_step", "target", "update", "window_loss", "window_residuals"]

KINDS = ("mlp", "cv", "ca")  # the network, constant velocity, constant acceleration
METHODS = ("window", "rls")  # how the network is trained online
SCALINGS = ("increment", "plain")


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
      outlier_gate: [m] a measurement farther than this from the one-step prediction and from
        constant-velocity extrapolation is rejected as an outlier, unless `outlier_patience` in
        a row were (then the object really moved). The gate widens by itself for each sample
        missing since the last accepted measurement (the object moved unobserved meanwhile).
      outlier_patience: consecutive rejections after which a measurement is accepted anyway.
      bounded_change: "increment" MLP: the predicted change of step is shrunk to at most the
        largest one the network has been trained on (`state.largest_change`), so a network fitted
        to one abrupt turn cannot extrapolate beyond it (docs/conformal.md; off by default).
      fallback: "mlp": forecast by constant-velocity extrapolation instead of the network
        while that one's recent errors are the smaller (the sum over leads of its e_j, scored
        beside the network's own; docs/predictor.md). Needs `error_horizon` > 0.
      error_horizon: L, the lead times j = 1..L at which the predictor scores its own
        predictions (0: no scoring). The controller raises it to its N_p.
      error_window: W, the scored samples over which e_j is the maximum error.
      miscoverage: alpha, the long-run share of lead-j errors that may exceed the conformal
        bound q_j = s_j e_j (docs/conformal.md).
      quantile_gain: the step of the bound's inflation s_j (starting at 1, the window maximum):
        each scored error moves it by quantile_gain * (1{error > q_j} - alpha).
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

    kind: str = static("mlp", choices=KINDS)
    method: str = static("window", choices=METHODS)
    window: int = static(100, minimum=1)
    hidden: int = static(10, minimum=1)
    iterations: int = static(2, minimum=0)
    scaling: str = static("increment", choices=SCALINGS)
    position_scale: jax.Array = leaf(0.5, shape=(), positive=True)
    step_scale: jax.Array = leaf(0.02, shape=(), positive=True)
    output_scale: jax.Array = leaf(0.002, shape=(), positive=True)
    damping: jax.Array = leaf(1e-2, shape=(), positive=True)
    init_scale: jax.Array = leaf(0.25, shape=(), positive=True)
    outlier_gate: jax.Array = leaf(0.25, shape=(), positive=True)
    outlier_patience: jax.Array = leaf(3, shape=(), positive=True)
    bounded_change: bool = static(False)
    fallback: bool = static(False)
    error_horizon: int = static(0, minimum=0)
    error_window: int = static(20, minimum=1)
    miscoverage: jax.Array = leaf(0.05, shape=(), positive=True)
    quantile_gain: jax.Array = leaf(1.0, shape=(), positive=True)
    forgetting: jax.Array = leaf(0.99, shape=(), positive=True)
    process_noise: jax.Array = leaf(1.0, shape=(), nonnegative=True)
    prior_variance: jax.Array = leaf(1e4, shape=(), positive=True)
    noise_variance: jax.Array = leaf(1.0, shape=(), positive=True)
    innovation_gate: jax.Array = leaf(5.0, shape=(), positive=True)

    def __post_init__(self):
        factor = concrete(self.forgetting)  # None while traced
        if factor is not None and not factor <= 1.0:
            raise ValueError(f"PredictorConfig.forgetting: expected a factor in (0, 1], "
                             f"got {float(factor)}")
        alpha = concrete(self.miscoverage)
        if alpha is not None and not alpha < 1.0:
            raise ValueError(f"PredictorConfig.miscoverage: expected alpha in (0, 1), "
                             f"got {float(alpha)}")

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
    def candidates(self) -> int:
        """The forecasts scored apart for `fallback`: 2 (the network, constant velocity), else 0."""
        return 2 if self.kind == "mlp" and self.fallback and self.error_horizon else 0

    @property
    def covariance_size(self) -> int:
        """The covariance's side: n for "rls", 0 for "window" (and for the baselines)."""
        return self.weight_count if self.kind == "mlp" and self.method == "rls" else 0

    @classmethod
    def paper(cls, **overrides) -> PredictorConfig:
        """N = 100, 9-10-3, with this project's scaling (docs/predictor.md)."""
        return cls(**overrides)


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
    largest_change: jax.Array  # () the largest scaled training target |y| so far
    last_measured: jax.Array  # (3,) the last accepted measurement
    unseen: jax.Array  # () int32 updates since it (missing or rejected measurements)
    largest_step: jax.Array  # () [m] the largest mean step per sample between two accepted
    #                          measurements (a restart's jump aside): the speed `reach` assumes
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
    inflation: jax.Array  # (L,) s_j, adapted so that lead j's errors exceed s_j e_j at rate alpha
    quantile: jax.Array  # (L,) q_j = s_j e_j: the online conformal bound of lead j's error [m]
    # `fallback` (C = config.candidates: 2, or 0 without it): each candidate's own forecasts
    # and scored errors (the network's, constant velocity's), beside those of the forecast given
    own_forecasts: jax.Array  # (C, L, L, 3)
    own_errors: jax.Array  # (C, W, L), valid where `error_valid` is
    use_cv: jax.Array  # () bool, constant velocity's e_j are the smaller: it forecasts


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
        skipped=zi, rejected=zi, streak=zi, largest_change=jnp.zeros((), dtype),
        last_measured=jnp.zeros(3, dtype), unseen=zi, largest_step=jnp.zeros((), dtype),
        forecasts=jnp.zeros((L, L, 3), dtype), forecast_valid=jnp.zeros(L, bool),
        informed=jnp.zeros((), bool),
        errors=jnp.zeros((W, L), dtype), error_valid=jnp.zeros((W, L), bool), error_head=zi,
        error=jnp.zeros(L, dtype), inflation=jnp.ones(L, dtype), quantile=jnp.zeros(L, dtype),
        own_forecasts=jnp.zeros((config.candidates, L, L, 3), dtype),
        own_errors=jnp.zeros((config.candidates, W, L), dtype), use_cv=jnp.zeros((), bool))


def error_estimate(errors: jax.Array, valid: jax.Array) -> jax.Array:
    """e_j from the ring of scored errors (W, L) and its mask: the largest valid error of each
    lead time, 0 where none is valid; (L,)."""
    return jnp.max(jnp.where(valid, errors, 0.0), axis=0, initial=0.0)


def conformal_step(inflation: jax.Array, error: jax.Array, bound: jax.Array, alpha: jax.Array,
                   gain: jax.Array) -> jax.Array:
    """One adaptive-conformal update of the bounds' inflations s (L,) by the scored errors (L,)
    against the bounds (L,) they were held to: s <- max(0, s + gain (1{error > bound} - alpha)).
    The bound is s_j e_j: the score is the error relative to the recent maximum e_j.

    Whatever the errors, the share above the bound in force tends to alpha
    (|share - alpha| <= (max s / gain + 1) / samples: adaptive conformal inference, Gibbs and
    Candes 2021, in the quantile-tracking form of Angelopoulos, Candes and Tibshirani 2023, on
    the score error / e_j): docs/conformal.md."""
    miss = (error > bound).astype(inflation.dtype)
    return jnp.maximum(inflation + gain * (miss - alpha), 0.0)


def _score(state: PredictorState, measurement: jax.Array, accept: jax.Array) -> PredictorState:
    """Score the stored forecasts of this sample against its accepted measurement (3,): the
    forecast made j updates ago for j samples ahead is forecasts[j - 1, j - 1]. A missing or
    rejected measurement scores nothing (the ring, e_j and q_j stay as they were)."""
    cfg = state.config
    lead = jnp.arange(cfg.error_horizon)
    # a safe norm: an exact forecast (a still object) has a zero error, whose norm's derivative
    # is NaN and would reach a reverse pass through the margin even at prediction_margin = 0
    err = safe_norm(state.forecasts[lead, lead] - measurement[None, :])  # (L,)
    ok = state.forecast_valid & jnp.isfinite(err)
    row = state.error_head
    err = jnp.where(ok, err, 0.0)
    errors = jnp.where(accept, state.errors.at[row].set(err), state.errors)
    valid = jnp.where(accept, state.error_valid.at[row].set(ok), state.error_valid)
    estimate = error_estimate(errors, valid)
    # the bound is in force once a lead has an error behind it: the first score calibrates
    calibrated = jnp.any(state.error_valid, axis=0)
    inflation = jnp.where(accept & ok & calibrated,
                          conformal_step(state.inflation, err, state.quantile, cfg.miscoverage,
                                         cfg.quantile_gain), state.inflation)
    if cfg.candidates:  # each candidate's own errors, scored on the same samples
        own = safe_norm(state.own_forecasts[:, lead, lead] - measurement[None, None, :])  # (C, L)
        own = jnp.where(ok[None, :] & jnp.isfinite(own), own, 0.0)
        own_errors = jnp.where(accept, state.own_errors.at[:, row].set(own), state.own_errors)
        own_estimate = jax.vmap(error_estimate, (0, None))(own_errors, valid)  # (C, L)
        state = state._replace(own_errors=own_errors,
                               use_cv=jnp.sum(own_estimate[1]) < jnp.sum(own_estimate[0]))
    return state._replace(
        errors=errors, error_valid=valid,
        error_head=jnp.where(accept, (row + 1) % cfg.error_window, row),
        error=estimate, inflation=inflation, quantile=inflation * estimate)


def _remember(state: PredictorState) -> PredictorState:
    """Push the forecast of the updated state (what a controller is given this sample), to be
    scored if it was made from an informed history."""
    L = state.config.error_horizon
    new = {}
    if state.config.candidates:
        network = predict(state._replace(use_cv=jnp.zeros((), bool)), L)
        own = jnp.stack([network, extrapolated(state.history, L)])  # (C, L, 3)
        new["own_forecasts"] = jnp.concatenate([own[:, None], state.own_forecasts[:, :-1]], 1)
        path = jnp.where(state.use_cv, own[1], own[0])
    else:
        path = predict(state, L)
    return state._replace(
        forecasts=jnp.concatenate([path[None], state.forecasts[:-1]]),
        forecast_valid=jnp.concatenate([state.informed[None], state.forecast_valid[:-1]]), **new)


def reset(state: PredictorState, key: jax.Array) -> PredictorState:
    """Fresh weights, damping and covariance, keeping the window and the history."""
    fresh = init(state.config, key, state.history.dtype)
    return state._replace(weights=fresh.weights, damping=fresh.damping,
                          covariance=fresh.covariance)


def one_step(state: PredictorState, history: jax.Array | None = None) -> jax.Array:
    """Prediction of the next position from a (3, 3) history (default: the state's): (3,)."""
    cfg = state.config
    h = state.history if history is None else history
    if cfg.kind == "cv":
        return _steady(h)
    if cfg.kind == "ca":
        return 3 * h[0] - 3 * h[1] + h[2]
    out = mlp(state.weights, features(cfg, h, state.origin))
    if cfg.bounded_change and cfg.scaling == "increment":
        size = safe_norm(out)
        out = out * jnp.minimum(1.0, state.largest_change / jnp.maximum(size, 1e-30))
    out = decode(cfg, h, out)
    return jnp.where(state.use_cv, _steady(h), out) if cfg.candidates else out


def _steady(history: jax.Array) -> jax.Array:
    """The next position by constant velocity from a (3, 3) history (newest first): (3,)."""
    return 2 * history[0] - history[1]


def reach(state: PredictorState, horizon: int, unmeasured_step) -> jax.Array:
    """(horizon,) [m] how far the object may be from its last measurement at each of the next
    `horizon` samples: (unseen + j) times the largest step per sample it was measured at,
    j = 1..horizon, or `unmeasured_step` () [m] per sample until two measurements have measured
    a step (an object seen once says nothing of its speed)."""
    lead = jnp.arange(1, horizon + 1, dtype=state.largest_step.dtype)
    step = jnp.where(state.samples >= 2, state.largest_step, unmeasured_step)
    return (state.unseen.astype(lead.dtype) + lead) * step


def extrapolated(history: jax.Array, horizon: int) -> jax.Array:
    """Constant-velocity extrapolation of a (3, 3) history (newest first): (horizon, 3)."""
    lead = jnp.arange(1, horizon + 1, dtype=history.dtype)[:, None]
    return history[0][None, :] + lead * (history[0] - history[1])[None, :]


def predict(state: PredictorState, horizon: int) -> jax.Array:
    """Recursive multi-step prediction, outputs fed back as inputs: (horizon, 3)."""

    def body(h, _):
        nxt = one_step(state, h)
        return jnp.concatenate([nxt[None], h[:2]]), nxt

    return jax.lax.scan(body, state.history, None, length=horizon)[1]


def _kept(ok: jax.Array, new: dict, state: PredictorState) -> dict:
    """The state fields in `new` where `ok`, their old values elsewhere."""
    return {k: jax.tree.map(lambda a, b: jnp.where(ok, a, b), v, getattr(state, k))
            for k, v in new.items()}


def update(state: PredictorState, measurement: jax.Array) -> PredictorState:
    """Take one measurement (3,) [m]; NaN or inf means missing.

    A missing measurement, or an outlier (farther than `outlier_gate` from the one-step
    prediction), is skipped: the history rolls on with the model's prediction, the weights and the
    window are untouched, and a counter records it. The first measurement after such samples,
    if farther from the imputed prediction than any step the object was measured to make, has
    its error spread over the imputed rows (docs/predictor.md). A pair enters the window only
    when its three inputs and its target were all measured.
    """
    cfg = state.config
    dtype = state.history.dtype
    measurement = jnp.asarray(measurement, dtype)
    first = state.samples == 0
    finite = jnp.all(jnp.isfinite(measurement))
    pred = one_step(state)
    safe_meas = jnp.where(finite, measurement, pred)
    # an outlier is far from the model's prediction and from constant-velocity extrapolation:
    # near the latter it is the network that is off (overfitted to an abrupt turn), and
    # rejecting the measurement would keep it from ever learning better
    jump = jnp.minimum(jnp.sqrt(jnp.sum((safe_meas - pred) ** 2)),
                       jnp.sqrt(jnp.sum((safe_meas - _steady(state.history)) ** 2)))
    # after samples missing, both extrapolations are that many samples old: widen the gate by
    # them (not by the rejections in a row just before, which `outlier_patience` counts)
    far = jump > cfg.outlier_gate * (1 + state.unseen - state.streak).astype(dtype)
    patience = cfg.outlier_patience  # traced, so of the caller's dtype: compare in it
    streak = (state.streak + 1).astype(jnp.result_type(patience))
    outlier = finite & ~first & far & (streak < patience)
    accept = finite & ~outlier
    # After `outlier_patience` rejections in a row the object really moved: restart the history.
    restart = accept & (first | (state.streak > 0) & far)
    origin = jnp.where(first & accept, safe_meas, state.origin)

    # training pair: inputs from the current history, target = this measurement
    pair_ok = accept & ~restart & jnp.all(state.real)
    x = features(cfg, state.history, origin).astype(dtype)
    y = target(cfg, state.history, safe_meas).astype(dtype)
    slot = state.head
    inputs, targets, valid, head = state.inputs, state.targets, state.valid, state.head
    if cfg.window_size:
        inputs = jnp.where(pair_ok, inputs.at[slot].set(x), inputs)
        targets = jnp.where(pair_ok, targets.at[slot].set(y), targets)
        valid = jnp.where(pair_ok, valid.at[slot].set(True), valid)
        head = jnp.where(pair_ok, (slot + 1) % cfg.window, slot)

    new_row = jnp.where(accept, safe_meas, pred)
    shifted = jnp.concatenate([new_row[None], state.history[:2]])
    # The first measurement after samples unseen: the rows imputed meanwhile were the model's
    # own extrapolation, and shifting it in after them reads the gap's prediction error as one
    # sample's step. Where that error is larger than any step the object was measured to make
    # (it changed its motion unseen: a sphere unseen for 4 s was then extrapolated at 15 cm per
    # sample) it is spread over the gap instead: the row of the gap's t-th sample (of a + 1
    # since the last measurement) moves by t / (a + 1) of it, so the steps' mean is the
    # measured one. A smaller error is the model's own, and its imputation is kept.
    elapsed = (state.unseen + 1).astype(dtype)
    surprise = safe_norm(safe_meas - pred) > state.largest_step
    spread = jnp.maximum(elapsed - jnp.arange(3, dtype=dtype), 0.0) / elapsed  # (3,)
    imputed = jnp.concatenate([pred[None], state.history[:2]])
    corrected = imputed + spread[:, None] * (safe_meas - pred)[None, :]
    gap_ends = accept & ~first & (state.unseen > 0) & surprise
    history = jnp.where(restart, jnp.broadcast_to(safe_meas, (3, 3)),
                        jnp.where(gap_ends, corrected, shifted))
    step = (safe_meas - state.last_measured) / elapsed  # the gap's mean step per sample
    real = jnp.where(restart, jnp.array([True, False, False]),
                     jnp.concatenate([accept[None], state.real[:2]]))
    if cfg.error_horizon:
        state = _score(state, safe_meas, accept)
    count = lambda flag: flag.astype(state.samples.dtype)  # noqa: E731
    state = state._replace(
        history=history, real=real, origin=origin, inputs=inputs, targets=targets, valid=valid,
        head=head, samples=state.samples + count(accept), skipped=state.skipped + count(~finite),
        rejected=state.rejected + count(outlier), streak=jnp.where(outlier, state.streak + 1, 0),
        largest_change=jnp.where(pair_ok, jnp.maximum(state.largest_change, safe_norm(y)),
                                 state.largest_change),
        last_measured=jnp.where(accept, safe_meas, state.last_measured),
        largest_step=jnp.where(accept & ~first & ~restart,
                               jnp.maximum(state.largest_step, safe_norm(step)),
                               state.largest_step),
        unseen=jnp.where(accept, 0, state.unseen + 1),
        informed=jnp.where(restart, False, state.informed | accept))
    if cfg.kind == "mlp" and cfg.method == "rls":
        state = state._replace(**rls_step(state, x, y, pair_ok)._asdict())
    elif cfg.kind == "mlp" and cfg.iterations > 0:
        fit = jax.lax.fori_loop(0, cfg.iterations,
                                lambda _, f: lm_iteration(f, inputs, targets, valid),
                                start_fit(state))
        state = state._replace(**_kept(pair_ok, {"weights": fit.weights, "damping": fit.damping,
                                                 "loss": fit.loss}, state))
    return _remember(state) if cfg.error_horizon else state
