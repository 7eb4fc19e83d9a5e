"""Gradient-based tuning of the cost weights, beyond the paper: minimise a closed-loop objective
over log Q and log R with optax Adam on a training batch of random scenes, judged on a held-out
batch against the paper-preset weights and the best point of a grid sweep (docs/sensitivity.md).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxnmpc import nmpc, sensitivity
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario


def _mean(batch, config, params, key, objective, Q, R, **kw) -> float:
    """The mean objective over (scenes, eq9 parameters, phases) at weights Q, R."""
    cfg = config.replace(Q=jnp.asarray(Q, config.Q.dtype), R=jnp.asarray(R, config.R.dtype))
    return float(np.mean(sensitivity.evaluate(batch[0], cfg, params, key, objective,
                                              obstacle=batch[1], phase=batch[2], **kw)))


def tune(train: tuple[Scenario, jnp.ndarray, jnp.ndarray],
         held_out: tuple[Scenario, jnp.ndarray, jnp.ndarray], config: nmpc.NMPCConfig,
         params: ArmParams | None = None, key=None, *, objective: str = "safe_tracking",
         steps: int = 10, learning_rate: float = 0.1,
         grid: tuple[np.ndarray, np.ndarray] | None = None,
         progress: Callable[[str], None] | None = None, **kw) -> dict:
    """Adam on (log Q, log R) of the mean training objective.

    Args:
      train, held_out: (scenes, eq9 parameters, phases) as `scenarios.random_scenes` returns.
      config: the starting weights and every other setting (the paper preset is the baseline).
      grid: Q and R values of the grid baseline (default 4 x 4 log-spaced); its best point on
        the training batch is evaluated on the held-out one.
      kw: `chunk`, `devices`, `predictor_config` for the batched runs.

    Returns:
      {"history": [{step, Q, R, train}], "tuned": {Q, R, train, held_out},
       "preset": {...}, "grid_best": {...}}.
    """
    if steps < 0:
        raise ValueError(f"steps: must be >= 0, got {steps}")
    params = ArmParams.paper() if params is None else params
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = config.Q.dtype
    log_w = jnp.log(jnp.array([config.Q, config.R], dtype))
    opt = optax.adam(learning_rate)
    state = opt.init(log_w)
    history = []
    for step in range(steps + 1):
        Q, R = np.exp(np.asarray(log_w))
        cfg = config.replace(Q=jnp.asarray(Q, dtype), R=jnp.asarray(R, dtype))
        J, g = sensitivity.value_and_grad(train[0], cfg, params, key, objective, ("Q", "R"),
                                          obstacle=train[1], phase=train[2], **kw)
        history.append({"step": step, "Q": float(Q), "R": float(R), "train": float(np.mean(J))})
        if progress:
            progress(f"step {step}: Q={Q:.3g} R={R:.3g} train objective {np.mean(J):.4g}")
        if step == steps:
            break
        # chain rule to log space: dJ/dlog w = w dJ/dw
        grad = jnp.asarray([Q * np.mean(g["Q"]), R * np.mean(g["R"])], dtype)
        # optax raises its int step counter to float powers: standard promotion, whatever the
        # caller's setting (the tests run JAX's strict promotion)
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(grad, state)
            log_w = optax.apply_updates(log_w, updates)
    best = min(history, key=lambda h: h["train"])
    out = {"history": history, "objective": objective}
    out["tuned"] = {**best, "held_out": _mean(held_out, config, params, key, objective,
                                              best["Q"], best["R"], **kw)}
    out["preset"] = {"Q": float(config.Q), "R": float(config.R),
                     "held_out": _mean(held_out, config, params, key, objective,
                                       config.Q, config.R, **kw)}
    Qs, Rs = grid if grid is not None else (np.geomspace(0.25, 4, 4), np.geomspace(0.0125, 0.2, 4))
    scores = [(_mean(train, config, params, key, objective, q, r, **kw), q, r)
              for q in Qs for r in Rs]
    score, q, r = min(scores)
    out["grid_best"] = {"Q": float(q), "R": float(r), "train": score,
                        "held_out": _mean(held_out, config, params, key, objective, q, r,
                                          **kw)}
    return out
