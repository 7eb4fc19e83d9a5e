"""The sliding window's fit (`method="window"`): Levenberg-Marquardt on the last N pairs,
the step solved exactly from the network's structure without forming the Jacobian
(docs/predictor.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc._pytree import all_finite
from jaxnmpc.predictor.network import MLP

__all__ = ["DAMPING_DECREASE", "DAMPING_INCREASE", "DAMPING_MAX", "DAMPING_MIN", "Fit",
           "lm_increment", "lm_iteration", "lm_step", "start_fit", "window_loss",
           "window_residuals"]

if TYPE_CHECKING:
    from jaxnmpc.predictor import PredictorState

# damping after an accepted / a rejected step, and its range
DAMPING_DECREASE, DAMPING_INCREASE = 3.0, 4.0
DAMPING_MIN, DAMPING_MAX = 1e-9, 1e6


def window_loss(weights: MLP, state: PredictorState) -> jax.Array:
    """Half the sum of squared scaled one-step errors over the valid window pairs."""
    r = window_residuals(weights, state)
    return 0.5 * jnp.sum(r * r)


def window_residuals(weights: MLP, state: PredictorState) -> jax.Array:
    """Masked one-step errors of the window, flattened pair-major: (3N,)."""
    return _forward_pairs(weights, state.inputs, state.targets, state.valid)[1].reshape(-1)


def _forward_pairs(w: MLP, X: jax.Array, Y: jax.Array, valid: jax.Array):
    """Hidden activations (N, H) and masked residuals (N, 3) of the window pairs X (N, 9) -> Y."""
    h = jnp.tanh(X @ w.W1.T + w.b1[None, :])
    return h, jnp.where(valid[:, None], h @ w.W2.T + w.b2[None, :] - Y, 0.0)


class Fit(NamedTuple):
    """Carry of the Levenberg-Marquardt iterations of one update. The hidden activations and
    residuals at `weights` come from the previous step's trial, so each step runs one forward
    pass of the window, not two."""

    weights: MLP
    damping: jax.Array  # () Levenberg-Marquardt damping
    loss: jax.Array  # () window loss at `weights`
    hidden: jax.Array  # (N, H) tanh activations at `weights`
    residuals: jax.Array  # (N, 3) masked one-step errors at `weights`


def start_fit(state: PredictorState) -> Fit:
    h, r = _forward_pairs(state.weights, state.inputs, state.targets, state.valid)
    return Fit(state.weights, state.damping, 0.5 * jnp.sum(r * r), h, r)


def _lm_solve(fit: Fit, X: jax.Array, valid: jax.Array):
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
    gram = _gram(z)
    T, Q, G = gram[:n, :n], gram[:n, n:], gram[n:, n:]
    zr = z.T @ r  # (n + H + 1, 3): the hidden gradient needs only the output weights' mixing
    g_hidden = (zr[:n].reshape(H, 10, 3) * w.W2.T[:, None, :]).sum(-1).reshape(n)
    g_out = zr[n:]  # (H + 1, 3)
    # Marquardt scaling uses the diagonal of the full J^T J, before the elimination
    G_lam = G + _diag(lam * (jnp.diagonal(G) + 1))
    K = _solve(G_lam, jnp.concatenate([Q.T, g_out], axis=1))  # (H + 1, n + 3)
    KQ, Kg = K[:, :n], K[:, n:]
    M = (w.W2.T @ w.W2)[:, None, :, None]  # (H, 1, H, 1): W2^T W2 (x) 1 1^T
    # the hidden weights' normal matrix with the output layer eliminated (a Schur complement)
    schur = (M * (T - Q @ KQ).reshape(H, 10, H, 10)).reshape(n, n)
    schur = schur + _diag(lam * (jnp.diagonal(T) * jnp.repeat(jnp.diagonal(M[:, 0, :, 0]), 10) + 1))
    rhs = -g_hidden + ((Q @ Kg).reshape(H, 10, 3) * w.W2.T[:, None, :]).sum(-1).reshape(n)
    dh = _solve(schur, rhs[:, None])[:, 0].reshape(H, 10)
    P = (KQ.reshape(H + 1, H, 10) * dh[None]).sum(-1).T  # (H, H + 1)
    d_out = -(Kg.T + w.W2 @ P)  # (3, H + 1) the output layer's step
    return MLP(dh[:, :9], dh[:, 9], d_out[:, :H], d_out[:, H])


def _diag(v: jax.Array) -> jax.Array:
    """(n,) -> (n, n) diagonal matrix, as one elementwise op (`jnp.diag` builds a conditional)."""
    return jnp.eye(v.shape[0], dtype=v.dtype) * v[None, :]


# The closed loop's forward-mode derivatives push many tangents through every update (one per
# parameter: `jaxnmpc sensitivity`'s 108): the two rules below give each tangent the cost of a
# product, where differentiating the product and the factorisation op by op costs two products
# and a factorisation's derivative (O(n^3)) per tangent (docs/predictor.md).

@jax.custom_jvp
def _gram(z: jax.Array) -> jax.Array:
    """z^T z (k, k) of z (N, k)."""
    return z.T @ z


@_gram.defjvp
def _gram_jvp(primals, tangents):
    (z,), (dz,) = primals, tangents
    half = z.T @ dz  # d(z^T z) = dz^T z + z^T dz, the second the first's transpose
    return z.T @ z, half + half.T


@jax.custom_jvp
def _solve(A: jax.Array, B: jax.Array) -> jax.Array:
    """A^-1 B for a positive definite A (n, n) and B (n, k), by LU with partial pivoting.

    LU, not Cholesky: batched Cholesky on several CPU devices sharing the host's thread pool
    deadlocks in this XLA (docs/scaling.md). Called directly rather than via `jnp.linalg.solve`,
    whose wrapper adds a permutation loop and a custom linear solve of its own.
    """
    lu, _, perm = jax.lax.linalg.lu(A)
    return _substitute(lu, perm, B)


def _substitute(lu: jax.Array, perm: jax.Array, B: jax.Array) -> jax.Array:
    """A^-1 B from A's LU factors and row permutation."""
    y = jax.lax.linalg.triangular_solve(lu, B[perm], left_side=True, lower=True,
                                        unit_diagonal=True)
    return jax.lax.linalg.triangular_solve(lu, y, left_side=True, lower=False)


@_solve.defjvp
def _solve_jvp(primals, tangents):
    # d(A^-1 B) = A^-1 (dB - dA A^-1 B): the factors are the primal's, shared by every tangent
    (A, B), (dA, dB) = primals, tangents
    lu, _, perm = jax.lax.linalg.lu(A)
    X = _substitute(lu, perm, B)
    return X, _substitute(lu, perm, dB - dA @ X)


def lm_iteration(fit: Fit, X: jax.Array, Y: jax.Array, valid: jax.Array) -> Fit:
    """One Levenberg-Marquardt step on the window; a step that does not lower the loss (or is not
    finite) is rejected, keeping the weights and raising the damping."""
    step = _lm_solve(fit, X, valid)
    trial = jax.tree.map(jnp.add, fit.weights, step)
    h, r = _forward_pairs(trial, X, Y, valid)
    new = 0.5 * jnp.sum(r * r)
    accept = all_finite(new, step) & (new < fit.loss)
    lam = jnp.where(accept, fit.damping / DAMPING_DECREASE, fit.damping * DAMPING_INCREASE)
    lam = jnp.clip(lam, DAMPING_MIN, DAMPING_MAX)
    kept = jax.tree.map(lambda a, b: jnp.where(accept, a, b),
                        Fit(trial, lam, new, h, r), fit)
    return kept._replace(damping=lam)


def lm_increment(state: PredictorState) -> MLP:
    """The Levenberg-Marquardt step of the window at the state's weights and damping, as
    MLP-shaped increments, not applied (`lm_step` applies it when it lowers the loss)."""
    return _lm_solve(start_fit(state), state.inputs, state.valid)


def lm_step(state: PredictorState) -> PredictorState:
    """One Levenberg-Marquardt step on the window; a step that does not lower the loss (or is not
    finite) is rejected, keeping the weights and raising the damping."""
    fit = lm_iteration(start_fit(state), state.inputs, state.targets, state.valid)
    return state._replace(weights=fit.weights, damping=fit.damping, loss=fit.loss)
