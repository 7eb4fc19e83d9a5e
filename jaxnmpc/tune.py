"""Gradient-based tuning of the cost weights, beyond the paper: minimise a closed-loop objective
over log Q and log R with optax Adam on a training batch of random scenes, judged on a held-out
batch against the paper-preset weights and the best point of a grid sweep (docs/sensitivity.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxnmpc import nmpc, sensitivity
from jaxnmpc._validate import concrete
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

__all__ = ["GRID_POINTS", "GRID_SPAN", "REJECT_SHRINK", "TUNED", "tune"]

TUNED = ("Q", "R")  # the weights tuned, in log space
REJECT_SHRINK = 0.5  # the next step's length after a rejected one


class _Point(NamedTuple):
    """The best accepted weights so far."""

    log_w: jax.Array  # (2,) log Q, log R
    train: float  # mean training objective there
    grad: jax.Array | None  # (2,) its gradient in log space over the finite scenes
    opt_state: optax.OptState  # Adam's moments after the step that reached it


GRID_SPAN = 8.0  # the default grid's ratios Q / R span the config's / 8 to x 8
GRID_POINTS = 16


def _default_grid(config: nmpc.NMPCConfig, homogeneous: bool):
    """(Qs, Rs): where only Q / R matters, 16 ratios at the config's Q; else 4 x 4 log-spaced."""
    if homogeneous:
        Q0, R0 = float(config.Q), float(config.R)
        ratios = (Q0 / R0) * np.geomspace(1 / GRID_SPAN, GRID_SPAN, GRID_POINTS)
        return np.array([Q0]), Q0 / ratios
    return np.geomspace(0.25, 4, 4), np.geomspace(0.0125, 0.2, 4)


def _scale_invariant(config: nmpc.NMPCConfig) -> bool:
    """Whether the closed loop depends on (Q, R) only through Q / R: with every other weight of
    the cost (`nmpc.WEIGHTS`) at 0, scaling Q and R together scales the cost (and the merit's
    penalty, which follows the weights) and leaves every solve's minimiser where it was.
    Measured bit-for-bit on the tuner's scenes (docs/sensitivity.md)."""
    others = [concrete(getattr(config, w)) for w in nmpc.WEIGHTS if w not in TUNED]
    return all(w is not None and np.all(w == 0) for w in others)


def _finite_mean(J, g):
    """(mean objective, mean gradient in log Q, log R, scenes dropped) over the scenes whose
    objective and gradient are finite; None and None when none is."""
    J = np.asarray(J, np.float64)
    grads = np.stack([np.asarray(g["Q"], np.float64), np.asarray(g["R"], np.float64)], axis=1)
    ok = np.isfinite(J) & np.all(np.isfinite(grads), axis=1)
    if not np.any(ok):
        return None, None, int(J.size)
    return float(np.mean(J[ok])), grads[ok].mean(axis=0), int(np.sum(~ok))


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
    cfg = config.replace(Q=jnp.asarray(Q, config.Q.dtype), R=jnp.asarray(R, config.R.dtype))
    J = np.asarray(sensitivity.evaluate(batch[0], cfg, params, key, objective,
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
        ratios Q / R from 1/8 to 8 times the config's when the loop depends on the ratio alone,
        else 4 x 4 log-spaced values. Its best point on the training batch is reported with
        its held-out objective, and Adam starts there if it beats the config's weights.
      mode: how the gradient is taken (`sensitivity.value_and_grad`; "auto": forward mode, one
        call for Q and one for R).
      kw: `chunk`, `devices`, `predictor_config` for the batched runs.

    Returns:
      {"history": [{step, Q, R, train, dropped_scenes, stationary, regularised, accepted}],
       "tuned": {Q, R, train, held_out}, "preset": {...}, "grid_best": {...}}. Scenes whose
      objective or gradient is not finite (even run alone: `sensitivity.value_and_grad`) are
      left out of the means and counted
      (`dropped_scenes`); `stationary` is the mean share of the training runs' solves that
      ended at a recognised stationary point and `regularised` the number of their solves
      whose implicit derivative was regularised (`sensitivity.Diagnostics`); a step that
      does not lower the training objective is rejected (`accepted` False) and the next one,
      from the best point, is half as long. Without move or terminal weights the loop
      depends on Q / R alone, so the gradient's component along log Q + log R (round-off) is
      removed and the steps change the ratio. Every number is finite or None.
    """
    if steps < 0:
        raise ValueError(f"steps: must be >= 0, got {steps}")
    params = ArmParams.paper() if params is None else params
    key = jax.random.PRNGKey(0) if key is None else key
    dtype = config.Q.dtype
    opt = optax.adam(learning_rate)
    homogeneous = _scale_invariant(config)

    def evaluate(log_w):
        Q, R = np.exp(np.asarray(log_w, np.float64))
        cfg = config.replace(Q=jnp.asarray(Q, dtype), R=jnp.asarray(R, dtype))
        J, g, diagnostics = sensitivity.value_and_grad(
            train[0], cfg, params, key, objective, TUNED, obstacle=train[1],
            phase=train[2], mode=mode, **kw)
        # chain rule to log space: dJ/dlog w = w dJ/dw
        J, grad, dropped = _finite_mean(J, {"Q": Q * np.asarray(g["Q"]),
                                            "R": R * np.asarray(g["R"])})
        if grad is not None and homogeneous:
            grad = grad - np.mean(grad)  # the scale direction's derivative is round-off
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
    Qs, Rs = grid if grid is not None else _default_grid(config, homogeneous)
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
    out["tuned"] = {**tuned, "held_out": _mean(held_out, config, params, key, objective,
                                               tuned["Q"], tuned["R"], **kw)}
    out["preset"] = {"Q": float(config.Q), "R": float(config.R),
                     "held_out": _mean(held_out, config, params, key, objective,
                                       config.Q, config.R, **kw)}
    out["grid_best"] = {**grid_best, "held_out": _mean(held_out, config, params, key, objective,
                                                       grid_best["Q"], grid_best["R"], **kw)}
    return out
