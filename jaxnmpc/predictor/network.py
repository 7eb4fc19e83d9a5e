"""The predictor's network: the MLP 9-10-3 (tanh hidden layer, linear output), its inputs and
outputs under either scaling, and its Jacobian in the flattened weights (docs/predictor.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["decode", "features", "MLP", "mlp", "output_jacobian", "OUTPUTS", "target"]

if TYPE_CHECKING:
    from jaxnmpc.predictor import PredictorConfig

OUTPUTS = 3  # the network predicts a position


class MLP(NamedTuple):
    W1: jax.Array  # (H, 9)
    b1: jax.Array  # (H,)
    W2: jax.Array  # (3, H)
    b2: jax.Array  # (3,)


def mlp(w: MLP, x: jax.Array) -> jax.Array:
    """(9,) -> (3,)."""
    return w.W2 @ jnp.tanh(w.W1 @ x + w.b1) + w.b2


def features(config: PredictorConfig, history: jax.Array, origin: jax.Array) -> jax.Array:
    """Scaled network input from three positions, newest first: (3, 3) -> (9,)."""
    if config.scaling == "plain":
        return history.reshape(-1)
    p0, p1, p2 = history
    # the last change of step in the output's units: the same information as the previous step,
    # but an input of the target's own size, which conditions both fits (docs/predictor.md)
    return jnp.concatenate([(p0 - origin) / config.position_scale,
                            (p0 - p1) / config.step_scale,
                            (p0 - 2 * p1 + p2) / config.output_scale])


def target(config: PredictorConfig, history: jax.Array, nxt: jax.Array) -> jax.Array:
    """Scaled network output for the next position `nxt` (3,)."""
    if config.scaling == "plain":
        return nxt
    return (nxt - 2 * history[0] + history[1]) / config.output_scale


def decode(config: PredictorConfig, history: jax.Array, out: jax.Array) -> jax.Array:
    if config.scaling == "plain":
        return out
    return 2 * history[0] - history[1] + config.output_scale * out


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
