"""Gradient-based tuning of the cost weights, beyond the paper: minimise a closed-loop objective
over log Q and log R with optax Adam on a training batch of random scenes, judged on a held-out
batch against the paper-preset weights and the best point of a grid sweep (docs/sensitivity.md).

Every other weight of the cost (`nmpc.WEIGHTS`: the terminal, move and self-motion weights)
rides with Q, in the config's proportion to it. Scaling every weight together moves no solve, so
the loop depends on Q / R alone: one direction to search, one forward-mode derivative per step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxnmpc import nmpc, sensitivity
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

__all__ = ["GRID_POINTS", "GRID_SPAN", "REJECT_SHRINK", "TUNED", "tune", "weighted"]

TUNED = ("Q", "R")  # the weights tuned, in log space; the others ride with Q
REJECT_SHRINK = 0.5  # the next step's length after a rejected one


class _Point(NamedTuple):
    """The best accepted weights so far."""

    log_w: jax.Array  # (2,) log Q, log R
    train: float  # mean training objective there
    grad: jax.Array | None  # (2,) its gradient in log space over the finite scenes (sums to 0)
    opt_state: optax.OptState  # Adam's moments after the step that reached it


GRID_SPAN = 8.0  # the default grid's ratios Q / R span the config's / 8 to x 8
GRID_POINTS = 16


def weighted(config: nmpc.NMPCConfig, Q, R) -> nmpc.NMPCConfig:
    """The config with weights Q and R, every other weight of `nmpc.WEIGHTS` scaled by
    Q / config.Q (its proportion to Q kept). Scaling every weight by c scales the cost and the
    merit's and elastic penalties (which follow the weights' sum) and moves no solve
    (tests/test_tune.py checks it bit for bit), so the loop depends on Q / R alone."""
    dtype = config.Q.dtype
    Q = jnp.asarray(Q, dtype)
    scale = Q / config.Q
    others = {w: getattr(config, w) * scale for w in nmpc.WEIGHTS if w not in TUNED}
    return config.replace(Q=Q, R=jnp.asarray(R, dtype), **others)


def _weights(config: nmpc.NMPCConfig) -> dict:
    """{weight: float} of every weight of the cost (what tune.json reports per point)."""
    return {w: float(getattr(config, w)) for w in nmpc.WEIGHTS}


def _default_grid(config: nmpc.NMPCConfig):
    """(Qs, Rs): 16 ratios Q / R at the config's Q, from 1/8 to 8 times the config's ratio."""
    Q0, R0 = float(config.Q), float(config.R)
    ratios = (Q0 / R0) * np.geomspace(1 / GRID_SPAN, GRID_SPAN, GRID_POINTS)
    return np.array([Q0]), Q0 / ratios


def _finite_mean(J, g_log_R):
    """(mean objective, mean gradient in (log Q, log R), scenes dropped) over the scenes whose
    objective and gradient are finite; None and None when none is. With the loop a function
    of Q / R, d/dlog Q = -d/dlog R."""
    J = np.asarray(J, np.float64)
    g = np.asarray(g_log_R, np.float64)
    ok = np.isfinite(J) & np.isfinite(g)
    if not np.any(ok):
        return None, None, int(J.size)
    mean = float(np.mean(g[ok]))
    return float(np.mean(J[ok])), np.array([-mean, mean]), int(np.sum(~ok))


def _describe(h: dict) -> str:
    train = "non-finite" if h["train"] is None else f"{h['train']:.4g}"
    return (f"step {h['step']}: Q={h['Q']:.3g} R={h['R']:.3g} train objective {train}"
            f", {100 * h['stationary']:.1f}% of solves stationary"
            + (f", {h['regularised']} derivative(s) regularised" if h["regularised"] else "")
            + ("" if h["accepted"] else " (rejected)")
            + (f", {h['dropped_scenes']} scene(s) dropped" if h["dropped_scenes"] else ""))


def _mean(batch, config, params, key, objective, Q, R, **kw) -> float:
    """The mean objective over (scenes, eq9 parameters, phases) at weights Q, R, over the
    scenes where it is finite (None if none is)."""
    J = np.asarray(sensitivity.evaluate(batch[0], weighted(config, Q, R), params, key, objective,
                                        obstacle=batch[1], phase=batch[2], **kw), np.float64)
    return float(np.mean(J[np.isfinite(J)])) if np.any(np.isfinite(J)) else None


def tune(train: tuple[Scenario, jnp.ndarray, jnp.ndarray],
         held_out: tuple[Scenario, jnp.ndarray, jnp.ndarray], config: nmpc.NMPCConfig,
         params: ArmParams | None = None, key=None, *, objective: str = "safe_tracking",
         steps: int = 10, learning_rate: float = 0.1,
         grid: tuple[np.ndarray, np.ndarray] | None = None,
         progress: Callable[[str], None] | None = None, mode: str = "auto", **kw) -> dict:
    """A grid search, then Adam on (log Q, log R) of the mean training objective from the
    better of the grid's best point and the config's weights.

    Args:
      train, held_out: (scenes, eq9 parameters, phases) as `scenarios.random_scenes` returns.
      config: the starting weights and every other setting (the paper preset is the baseline).
      grid: Q and R values of the grid (the product is searched); default: 16 log-spaced
        ratios Q / R from 1/8 to 8 times the config's, at its Q. Its best point on the training
        batch is reported with its held-out objective, and Adam starts there if it beats the
        config's weights.
      mode: how the gradient in R is taken (`sensitivity.value_and_grad`; "auto": forward
        mode).
      kw: `chunk`, `devices`, `predictor_config` for the batched runs.

    Returns:
      {"history": [{step, Q, R, train, dropped_scenes, stationary, regularised, accepted}],
       "tuned": {every weight, train, held_out}, "preset": {...}, "grid_best": {...}} (the
      weights riding with Q as `weighted` makes them). Scenes whose
      objective or gradient is not finite (even run alone: `sensitivity.value_and_grad`) are
      left out of the means and counted
      (`dropped_scenes`); `stationary` is the mean share of the training runs' solves that
      ended at a recognised stationary point and `regularised` the number of their solves
      whose implicit derivative was regularised (`sensitivity.Diagnostics`); a step that
      does not lower the training objective is rejected (`accepted` False) and the next one,
      from the best point, is half as long. The loop depends on Q / R alone (`weighted`), so
      the gradient is the derivative in log R, and log Q's is its negative: every step
      changes the ratio and keeps Q R. Every number is finite or None.
    """
    if steps < 0:
        raise ValueError(f"steps: must be >= 0, got {steps}")
    if not (float(config.Q) > 0 and float(config.R) > 0):  # log space; the others ride with Q
        raise ValueError(f"config.Q, config.R: must be > 0 to tune, got {float(config.Q)}, "
                         f"{float(config.R)}")
    params = ArmParams.paper() if params is None else params
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = config.Q.dtype
    opt = optax.adam(learning_rate)

    def evaluate(log_w):
        Q, R = np.exp(np.asarray(log_w, np.float64))
        J, g, diagnostics = sensitivity.value_and_grad(
            train[0], weighted(config, Q, R), params, key, objective, ("R",),
            obstacle=train[1], phase=train[2], mode=mode, **kw)
        # chain rule to log space: dJ/dlog R = R dJ/dR
        J, grad, dropped = _finite_mean(J, R * np.asarray(g["R"]))
        grad = None if grad is None else jnp.asarray(grad, dtype)
        runs = {"stationary": float(np.mean(diagnostics.stationary)),
                "regularised": int(np.sum(diagnostics.regularised))}
        return (Q, R), J, grad, dropped, runs

    history = []

    def record(step, Q, R, J, dropped, runs, accepted):
        history.append({"step": step, "Q": float(Q), "R": float(R), "train": J,
                        "dropped_scenes": dropped, **runs, "accepted": accepted})
        if progress:
            progress(_describe(history[-1]))

    # a coarse global search first: the loop is piecewise in the weights (the arm passes an
    # obstacle one way or the other), and a gradient step does not cross from one piece to a
    # better one; the gradient then refines the better of the grid's best and the preset
    Qs, Rs = grid if grid is not None else _default_grid(config)
    scores = [(_mean(train, config, params, key, objective, q, r, **kw), float(q), float(r))
              for q in Qs for r in Rs]
    score, q, r = min(scores, key=lambda x: np.inf if x[0] is None else x[0])
    grid_best = {"Q": q, "R": r, "train": score}
    preset = _mean(train, config, params, key, objective, config.Q, config.R, **kw)
    start = (q, r) if score is not None and (preset is None or score < preset) else (
        config.Q, config.R)
    log_w = jnp.log(jnp.asarray(start, dtype))
    (Q, R), J, grad, dropped, runs = evaluate(log_w)
    best = _Point(log_w, J, grad, opt.init(log_w))
    record(0, Q, R, J, dropped, runs, J is not None)
    shrink = 1.0
    for step in range(1, steps + 1):
        if best.grad is None:  # no scene gave a finite gradient: nothing to step on
            break
        # optax raises its int step counter to float powers: standard promotion, whatever the
        # caller's setting (the tests run JAX's strict promotion)
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = opt.update(best.grad, best.opt_state)
            candidate = best.log_w + shrink * updates
        (Q, R), J, grad, dropped, runs = evaluate(candidate)
        # a step that does not lower the training objective is rejected and the next one from
        # the best point is half as long: the landscape is piecewise (docs/sensitivity.md)
        accepted = J is not None and (best.train is None or J < best.train)
        record(step, Q, R, J, dropped, runs, accepted)
        if accepted:
            best, shrink = _Point(candidate, J, grad, opt_state), 1.0
        else:
            shrink *= REJECT_SHRINK
    # accepted steps only ever lower the objective: the last accepted entry is the best
    tuned = next((h for h in reversed(history) if h["accepted"]), history[0])
    out = {"history": history, "objective": objective}
    for name, point in (("tuned", tuned), ("preset", {"Q": float(config.Q),
                                                       "R": float(config.R)}),
                        ("grid_best", grid_best)):
        out[name] = {**point, **_weights(weighted(config, point["Q"], point["R"])),
                     "held_out": _mean(held_out, config, params, key, objective, point["Q"],
                                       point["R"], **kw)}
    return out
