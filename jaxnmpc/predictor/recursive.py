"""The recursive least-squares fit (`method="rls"`): one extended-Kalman update of all the
network's weights and of their covariance per pair (docs/predictor.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.flatten_util
import jax.numpy as jnp

from jaxnmpc._pytree import all_finite
from jaxnmpc.predictor.network import MLP, OUTPUTS, output_jacobian

__all__ = ["rls_step", "TINY"]

if TYPE_CHECKING:
    from jaxnmpc.predictor import PredictorState

TINY = 1e-30  # guards a division by a norm that may be zero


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
    ok = ok & all_finite(Kt, Zt, e)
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
