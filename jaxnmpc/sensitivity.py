"""Closed-loop sensitivities: derivatives of a whole run's figure of merit, through the plant,
the predictors' online training and the NMPC solves (implicitly differentiated or through their
iterations, docs/nmpc.md), in reverse mode (`jax.grad`, one `jax.checkpoint` per step to bound
memory) or, for a few parameters, in forward mode (`jax.jvp`).

Parameter groups (`wrt`):
  each weight of the cost's terms, `nmpc.WEIGHTS` ("Q", "R" of eq. (5), "terminal_weight",
    "move_weight", "self_motion_weight", and any term added to `nmpc.COST_TERMS`);
  "plant": every `ArmParams` leaf of the simulated arm (the controller's model held fixed:
    how much the run suffers when the real arm differs from the model);
  "model": every `ArmParams` leaf of the controller's model (the plant held fixed);
  "q0": the initial joint angles;
  "obstacle": the eq. (9)-family parameters of sphere 0 (`scenarios.EQ9_NAMES`), rebuilt from
    `obstacle_params` at the sampling instants.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from jaxnmpc import closed_loop, nmpc
from jaxnmpc.batching import batch_size, map_batched
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import EQ9_NAMES, Scenario, eq9_family, sample_times

__all__ = ["check", "CHECK_ATOL", "CHECK_RTOL", "CHECK_STEPS", "check_summary",
           "closed_loop_objective", "derivative_rows", "Diagnostics", "effort", "evaluate",
           "at_kkt", "FORWARD_MAX", "GROUPS", "items", "KKT_SOLVES", "LOCAL", "MODES",
           "nonfinite", "OBJECTIVES",
           "safe_tracking", "Sensitivity", "sensitivity", "shared_theta", "soft_min_clearance",
           "tracking", "VALUE", "VALUE_AND_GRAD", "value_and_grad", "VALUE_AND_JVP"]

GROUPS = (*nmpc.WEIGHTS, "plant", "model", "q0", "obstacle")

# Solves run to their KKT point, where the implicit rule is the derivative of the run: tight
# certificates, a budget the slowest (cold) solve stays within, and enough interior-point
# iterations that an active clearance bound is met at its boundary, not held inside it at the
# barrier's offset (12, the real-time default, left the 20-s rectangle's implicit gradient
# 2-8% from its central differences on 30 of 100 parameters; 40: on none; docs/sensitivity.md)
KKT_SOLVES = dict(iterations=400, qp_iterations=40, tol=1e-10, decrease_tol=1e-12)


def at_kkt(config: nmpc.NMPCConfig) -> nmpc.NMPCConfig:
    """The config with its solves run to their KKT point (`KKT_SOLVES`) and implicitly
    differentiated: what `jaxnmpc sensitivity` differentiates by default."""
    dtype = config.tol.dtype
    return config.replace(differentiation="implicit", iterations=KKT_SOLVES["iterations"],
                          qp_iterations=KKT_SOLVES["qp_iterations"],
                          tol=jnp.asarray(KKT_SOLVES["tol"], dtype),
                          decrease_tol=jnp.asarray(KKT_SOLVES["decrease_tol"], dtype))


# --- differentiable figures of merit of a Trace ----------------------------------------------

def tracking(trace: closed_loop.Trace) -> jax.Array:
    """RMS distance of the end-effector to the desired point over the run [m]."""
    return jnp.sqrt(jnp.mean(trace.tracking_error**2))


def soft_min_clearance(trace: closed_loop.Trace, temperature: float = 0.01) -> jax.Array:
    """A smooth lower bound of the run's minimum true clearance [m]:
    -tau log sum_k exp(-D_k / tau), within tau log K of the minimum."""
    return -temperature * jax.nn.logsumexp(-trace.clearance / temperature)


def effort(trace: closed_loop.Trace) -> jax.Array:
    """Mean squared voltage relative to the paper's 24 V bound (nmpc.VOLTAGE_BOUND)."""
    return jnp.mean((trace.V / nmpc.VOLTAGE_BOUND) ** 2)


def safe_tracking(trace: closed_loop.Trace, d_min: float = 0.02, weight: float = 10.0) -> jax.Array:
    """Tracking plus a price on coming closer than d_min: the tuning objective [m]."""
    return tracking(trace) + weight * jax.nn.relu(d_min - soft_min_clearance(trace))


OBJECTIVES: dict[str, Callable[[closed_loop.Trace], jax.Array]] = {
    "tracking": tracking, "soft_min_clearance": soft_min_clearance, "effort": effort,
    "safe_tracking": safe_tracking}
LOCAL = ("q0", "obstacle")  # one value per scene; the other groups are shared by a batch


def closed_loop_objective(theta: dict, scenario: Scenario, config: nmpc.NMPCConfig,
                          params: ArmParams, key,
                          objective: Callable[[closed_loop.Trace], jax.Array],
                          obstacle_phase=0.0, **simulate_kwargs) -> jax.Array:
    """The objective of one closed-loop run with the parameters in `theta` (keys in GROUPS)."""
    return _run(theta, scenario, config, params, key, objective, obstacle_phase,
                **simulate_kwargs)[0]


class Diagnostics(NamedTuple):
    """What a run's derivative rests on, per scene ((n,) each from `value_and_grad`)."""

    stationary: jax.Array  # share of the run's solves at a recognised stationary point
    regularised: jax.Array  # how many of its solves' implicit derivatives were regularised


def _run(theta: dict, scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams, key,
         objective, obstacle_phase=0.0, remat: bool = True, **simulate_kwargs):
    """(objective, Diagnostics): the stationary fraction is the share of the run's solves that
    ended at a recognised stationary point, where the implicit rule's derivative is that of
    what ran; `regularised` counts the solves whose implicit derivative met a singular KKT
    matrix (a finite derivative of a nearby well-posed problem, `solver.kkt_matrix`)."""
    _check_wrt(theta)
    config = config.replace(**{k: theta[k] for k in nmpc.WEIGHTS if k in theta})
    model = theta.get("model", params)
    plant = theta.get("plant", params)
    if "q0" in theta:
        scenario = scenario.replace(q0=theta["q0"])
    if "obstacle" in theta:
        centers = scenario.obstacles.spheres.center
        t = sample_times(centers.shape[0], scenario.T, centers.dtype)
        path = jax.vmap(lambda t: eq9_family(t, theta["obstacle"], obstacle_phase))(t)
        scenario = scenario.replace(obstacles=scenario.obstacles.moved(centers.at[:, 0].set(path)))
    trace = closed_loop.simulate(scenario, config, model, key, plant_params=plant, remat=remat,
                                 **simulate_kwargs)
    return objective(trace), Diagnostics(
        stationary=jnp.mean(trace.converged.astype(trace.cost.dtype)),
        regularised=jnp.sum(trace.regularised.astype(jnp.int32)))


def _without_reverse(config: nmpc.NMPCConfig, differentiated: bool) -> nmpc.NMPCConfig:
    """The config of a run that reverse mode does not pass: the same iterations, in while loops
    that stop with each solve, where "unrolled"'s fixed-length loops (reverse mode's) run every
    pass of every scene in a batch. Pushed forward, "unrolled" solves run as "forward" ones
    (the tuner's 8-scene gradient 3x faster); a run nothing differentiates takes the implicit
    mode's loops, which under vmap pack the solves still running (25% faster there;
    docs/sensitivity.md)."""
    if not differentiated:
        return config.replace(differentiation="implicit")
    return config.replace(differentiation="forward") if (
        config.differentiation == "unrolled") else config


def _value(shared, item, objective):
    """One run whose every parameter group is the item's own (`item["theta"]`)."""
    config, params, key, pcfg = shared
    return closed_loop_objective(item["theta"], item["scene"], _without_reverse(config, False),
                                 params, key, objective, item["phase"], predictor_config=pcfg)


def _value_and_grad(shared, item, objective):
    theta, config, params, key, pcfg = shared
    local = {k: item[k] for k in LOCAL if k in item}

    def f(theta, local):
        return _run({**theta, **local}, item["scene"], config, params, key, objective,
                    item["phase"], predictor_config=pcfg)

    (J, diagnostics), (g_shared, g_local) = jax.value_and_grad(
        f, argnums=(0, 1), has_aux=True)(theta, local)
    return J, {**g_shared, **g_local}, diagnostics


def _value_and_jvp(shared, item, objective):
    """Forward mode: the run's value and its derivatives along the item's tangents
    `item["tangent"]` (the shapes of the groups it names, each with a leading axis of t
    tangents), vmapped: one primal run, t tangent lanes (t = 1: a plain jvp); (), (t,),
    Diagnostics. The groups it does not name are constants of the run: nothing of their
    derivatives is computed (a zero tangent would be, lane by lane)."""
    theta, config, params, key, pcfg = shared
    config = _without_reverse(config, True)
    full = {**theta, **{k: item[k] for k in LOCAL if k in item}}
    tangents = item["tangent"]
    fixed = {k: v for k, v in full.items() if k not in tangents}

    def f(moved):  # nothing to recompute in forward mode: no checkpoint
        return _run({**fixed, **moved}, item["scene"], config, params, key, objective,
                    item["phase"], remat=False, predictor_config=pcfg)

    def push(tangent):
        (J, diagnostics), (dJ, _) = jax.jvp(f, ({k: full[k] for k in tangents},), (tangent,))
        return J, dJ, diagnostics

    if jax.tree.leaves(tangents)[0].shape[0] == 1:  # one tangent (tune's): no lane axis at all
        J, dJ, diagnostics = push(jax.tree.map(lambda t: t[0], tangents))
        return J, dJ[None], diagnostics
    # the run does not depend on the tangents: it is computed once, unbatched
    return jax.vmap(push, out_axes=(None, 0, None))(tangents)


# module-level callables: map_batched caches compiled executables by function identity
VALUE = {n: functools.partial(_value, objective=f) for n, f in OBJECTIVES.items()}
VALUE_AND_GRAD = {n: functools.partial(_value_and_grad, objective=f) for n, f in OBJECTIVES.items()}
VALUE_AND_JVP = {n: functools.partial(_value_and_jvp, objective=f) for n, f in OBJECTIVES.items()}

MODES = ("auto", "forward", "reverse")
# "auto" differentiates in forward mode (a tangent per number, vmapped in one call) up to this
# many numbers per scene, else in reverse mode: on the 20-s rectangle (float64, solves to the
# KKT point) the forward run takes 0.9-1.1 s, each vmapped tangent about 0.1 s more, and
# reverse mode's gradient 1.4-2.4 s (docs/sensitivity.md).
FORWARD_MAX = 4


def _objective_name(objective: str) -> str:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: expected one of {tuple(OBJECTIVES)}, got {objective!r}")
    return objective


def items(scenes: Scenario, obstacle=None, phase=None) -> dict:
    """The per-scene batch: scenes with a leading axis, their eq. (9) parameters and phases
    (with "obstacle" a differentiable group) or none."""
    n = scenes.q0.shape[0]
    out = {"scene": scenes, "q0": scenes.q0,
           "phase": jnp.zeros(n) if phase is None else jnp.asarray(phase)}
    if obstacle is not None:
        out["obstacle"] = jnp.asarray(obstacle)
    return out


def shared_theta(config: nmpc.NMPCConfig, params: ArmParams) -> dict:
    """Every shared group. Reverse mode always differentiates with respect to all of them (it
    costs about the same for one parameter or many), so that one compiled executable serves
    every choice of `wrt`; forward mode's tangents are those of the `wrt` groups alone (a lane
    per number, so another choice is another program anyway)."""
    return {**{w: getattr(config, w) for w in nmpc.WEIGHTS}, "plant": params, "model": params}


def _check_wrt(wrt: Sequence[str]) -> None:
    unknown = set(wrt) - set(GROUPS)
    if unknown:
        raise ValueError(f"wrt: unknown groups {sorted(unknown)}; expected some of {GROUPS}")


def evaluate(scenes: Scenario, config, params, key, objective="tracking", theta=None,
             obstacle=None, phase=None, predictor_config=None, chunk=None, devices=None):
    """The objective of each scene's closed-loop run: (n,) NumPy array.

    theta: the shared groups (default `shared_theta(config, params)`); the scenes' own q0 and,
    when given, their eq. (9) sphere parameters `obstacle` (n, 7) and `phase` (n,).
    """
    n = scenes.q0.shape[0]
    theta = shared_theta(config, params) if theta is None else theta
    batch = items(scenes, obstacle, phase)
    local = {k: batch.pop(k) for k in LOCAL if k in batch}
    batch["theta"] = {**jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), theta),
                      **local}
    return _evaluate_items(batch, config, params, key, objective, predictor_config, chunk,
                           devices)


def _evaluate_items(batch, config, params, key, objective, predictor_config, chunk=None,
                    devices=None):
    """The objective of each item's run, each with its own parameters `batch["theta"]`."""
    from jaxnmpc.predictor import PredictorConfig

    shared = (config, params, key, predictor_config or PredictorConfig())
    out, _ = map_batched(VALUE[_objective_name(objective)], shared, batch, chunk=chunk,
                         devices=devices)
    return out


def value_and_grad(scenes: Scenario, config, params, key, objective="tracking",
                   wrt: Sequence[str] = ("Q", "R"), obstacle=None, phase=None,
                   predictor_config=None, chunk=None, devices=None, mode: str = "auto"):
    """Each scene's objective, gradient and diagnostics: ((n,), {group: (n, ...)},
    Diagnostics of (n,) each) as NumPy arrays, for the groups in `wrt` ("obstacle" needs
    `obstacle` and `phase`).

    mode: "reverse" (one backward pass for every parameter), "forward" (one compiled call, a
    tangent per number in `wrt` vmapped: far less to compile and to hold in memory, a run
    that grows with the numbers), or "auto": forward mode for at most FORWARD_MAX numbers per
    scene, else reverse. The two are the same derivative (tests/test_cli_short_runs.py checks
    them against each other). Forward mode runs an "unrolled" config's solves as "forward"
    ones (the same iterations and derivative, in while loops: `nmpc.NMPCConfig`), and
    reverse mode refuses a "forward" config. (`evaluate`'s runs, which nothing
    differentiates, take the implicit mode's loops whatever the config's.)

    The stationary fraction is the share of a run's solves that ended at a recognised
    stationary point (`solver.CONVERGED`); at the others the implicit derivative is that of
    the KKT point the solve was approaching, not of the iterate it returned. `regularised`
    counts the solves whose implicit derivative met a singular KKT matrix (0 with "unrolled"
    derivatives, which have no KKT system).

    A scene whose value or gradient comes out of the batched program non-finite is run again
    alone (one more compiled program, the first time): the same arithmetic compiled for a
    batch has given NaN where the scene alone is finite (docs/sensitivity.md). Whatever is
    still not finite after that is returned as it is, for the caller to count.
    """
    from jaxnmpc.predictor import PredictorConfig

    name = _objective_name(objective)
    _check_wrt(wrt)
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if "obstacle" in wrt and obstacle is None:
        raise ValueError("obstacle: needed with wrt 'obstacle' (eq. (9) parameters per scene)")
    theta = shared_theta(config, params)
    shared = (theta, config, params, key, predictor_config or PredictorConfig())
    batch = items(scenes, obstacle, phase)
    one = {**theta, **{k: batch[k][0] for k in LOCAL if k in batch}}  # one scene's groups
    numbers = sum(np.size(x) for k in wrt for x in jax.tree.leaves(one[k]))
    forward = mode == "forward" or (mode == "auto" and numbers <= FORWARD_MAX)
    if not forward and config.differentiation == "forward":
        raise ValueError(f"config.differentiation: 'forward' passes forward mode only, and "
                         f"mode {mode!r} takes reverse mode here ({numbers} numbers); use "
                         f"'unrolled' (the same derivative) or mode 'forward'")

    def derivatives(batch, devices):
        if forward:
            return _forward(name, shared, one, batch, wrt, chunk, devices)
        (J, grads, diagnostics), _ = map_batched(VALUE_AND_GRAD[name], shared, batch,
                                                 chunk=chunk, devices=devices)
        return jax.tree.map(np.array, (J, {k: grads[k] for k in wrt}, diagnostics))

    J, grads, diagnostics = derivatives(batch, devices)
    if J.size > 1:
        alone = (devices or jax.local_devices())[:1]
        for i in np.flatnonzero(~_finite_rows(J, grads)):
            row = jax.tree.map(lambda x, i=i: np.asarray(x)[i: i + 1], batch)
            for out, single in zip(jax.tree.leaves((J, grads, diagnostics)),
                                   jax.tree.leaves(derivatives(row, alone)), strict=True):
                out[i] = single[0]
    return J, grads, diagnostics


def _forward(name, shared, one, batch, wrt, chunk, devices):
    """`value_and_grad` in forward mode: one call, vmapped over a tangent per number of the
    `wrt` groups, each that number's unit vector; the other groups have none."""
    flat, unravel = ravel_pytree({k: one[k] for k in wrt})
    n = batch_size(batch)
    if flat.size:
        tangents = jax.vmap(unravel)(np.eye(flat.size, dtype=flat.dtype))
    else:  # no numbers: one zero tangent (of a weight), for the value
        weight = nmpc.WEIGHTS[0]
        tangents = {weight: np.zeros((1, *np.shape(one[weight])), np.asarray(one[weight]).dtype)}
    tiled = jax.tree.map(lambda t: np.broadcast_to(t, (n, *np.shape(t))), tangents)
    # the diagnostics are the primal run's: the same for every tangent
    (J, dJ, diagnostics), _ = map_batched(VALUE_AND_JVP[name], shared,
                                          {**batch, "tangent": tiled}, chunk=chunk,
                                          devices=devices)
    grads = jax.vmap(unravel)(jnp.asarray(np.asarray(dJ)[:, :flat.size])) if flat.size else {}
    return jax.tree.map(np.array, (J, grads, diagnostics))


def _finite_rows(J, grads: dict) -> np.ndarray:
    """(n,) whether each scene's value and every derivative in `grads` are finite."""
    ok = np.isfinite(J)
    for g in jax.tree.leaves(grads):
        ok &= np.all(np.isfinite(g.reshape(len(J), -1)), axis=1)
    return ok


def _names(group: str, leaf) -> list[str]:
    if group == "obstacle" and np.size(leaf) == len(EQ9_NAMES):
        return [f"obstacle.{n}" for n in EQ9_NAMES]
    if np.ndim(leaf) == 0:
        return [group]
    return [f"{group}[{i}]" for i in range(np.size(leaf))]


def derivative_rows(theta: dict, value: float, grad: dict) -> list[dict]:
    """Rows {parameter, value, derivative, elasticity}; elasticity = d log J / d log p (None
    where p = 0). A non-finite derivative is None (JSON's null), its elasticity too: counted
    by `nonfinite`, never written as a number."""
    rows = []
    for group, sub in theta.items():
        paths = jax.tree_util.tree_flatten_with_path(sub)[0]
        for (path, leaf), g in zip(paths, jax.tree.leaves(grad[group]), strict=True):
            name = group + "".join(f".{k.name}" for k in path)
            for n, p, d in zip(_names(name, leaf), np.ravel(leaf), np.ravel(g), strict=True):
                d = float(d) if np.isfinite(d) else None
                rows.append({"parameter": n, "value": float(p), "derivative": d,
                             "elasticity": d * float(p) / value
                             if d is not None and p != 0 and value != 0 else None})
    return rows


def nonfinite(rows: list[dict]) -> int:
    """How many of `derivative_rows`'s derivatives were not finite."""
    return sum(r["derivative"] is None for r in rows)


class Sensitivity(NamedTuple):
    value: float  # the objective J of the run
    rows: list[dict]  # one per scalar parameter: {parameter, value, derivative, elasticity}
    stationary: float  # share of the run's solves at a recognised stationary point
    regularised: int  # solves whose implicit derivative was regularised (`Diagnostics`)


def _theta(scenario: Scenario, config, params, wrt, obstacle_params) -> dict:
    theta = {**shared_theta(config, params), "q0": scenario.q0}
    if "obstacle" in wrt:
        theta["obstacle"] = jnp.asarray(obstacle_params)
    return {k: theta[k] for k in wrt}


def sensitivity(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams, key,
                objective: str = "tracking",
                wrt: Sequence[str] = ("Q", "R", "plant", "q0"), obstacle_params=None,
                obstacle_phase=0.0, predictor_config=None, mode: str = "auto") -> Sensitivity:
    """The objective of one closed-loop run and its gradient with respect to the `wrt` groups,
    with the run's diagnostics (`value_and_grad`, whose `mode` this is)."""
    _check_wrt(wrt)
    if "obstacle" in wrt and obstacle_params is None:
        raise ValueError("obstacle_params: needed with wrt 'obstacle' (e.g. scenarios.EQ9)")
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], scenario)
    obstacle = None if obstacle_params is None else jnp.asarray(obstacle_params)[None]
    J, grads, diagnostics = value_and_grad(one, config, params, key, objective, wrt, obstacle,
                                           jnp.asarray([obstacle_phase]), predictor_config,
                                           mode=mode)
    theta = _theta(scenario, config, params, wrt, obstacle_params)
    rows = derivative_rows(theta, float(J[0]), jax.tree.map(lambda g: g[0], grads))
    return Sensitivity(float(J[0]), rows, float(diagnostics.stationary[0]),
                       int(diagnostics.regularised[0]))


CHECK_STEPS = (1e-3, 1e-4)  # relative steps of `check`'s central differences
CHECK_RTOL = 0.01  # two derivatives agree within this fraction of the larger
# ... or within this much in elasticity d log J / d log p: a parameter whose 1% change moves J
# by less than 1e-8 of itself is immaterial, and its differences are round-off
CHECK_ATOL = 1e-6


def check(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams, key,
          objective: str = "tracking", wrt: Sequence[str] = ("Q", "R", "plant", "q0"),
          obstacle_params=None, obstacle_phase=0.0, predictor_config=None,
          steps: Sequence[float] = CHECK_STEPS, rtol: float = CHECK_RTOL,
          chunk: int | None = None, result: Sensitivity | None = None,
          mode: str = "auto") -> Sensitivity:
    """`sensitivity`, each derivative beside central differences at the relative `steps`.

    Parameter p (scale s = |p|, or 1 where p = 0) is moved to p +- h s for each h; the
    2 len(steps) runs per parameter are one batch. Each row gains `fd_<h>` for each step and two
    flags: `smooth` (the two differences agree: the loop is smooth at this scale) and `agrees`
    (the gradient agrees with the finest difference), agreement meaning within `rtol` of the
    larger or CHECK_ATOL in elasticity. A derivative to trust is smooth and agrees.
    result: this run's `sensitivity` if already computed (with the same arguments); else
    computed here, differentiated in `mode`.
    """
    if len(steps) != 2 or min(steps) <= 0:
        raise ValueError(f"steps: expected two positive relative steps, got {tuple(steps)}")
    if result is None:
        result = sensitivity(scenario, config, params, key, objective, wrt, obstacle_params,
                             obstacle_phase, predictor_config, mode)
    theta = _theta(scenario, config, params, wrt, obstacle_params)
    flat, unravel = ravel_pytree(theta)
    scale = jnp.where(flat != 0, jnp.abs(flat), 1.0)
    h = jnp.asarray(steps, flat.dtype)
    eye = jnp.diag(scale)
    moves = jnp.concatenate([sign * hi * eye for hi in h for sign in (1.0, -1.0)])  # (4n, n)
    m = moves.shape[0]
    # every group at its value, as `evaluate` passes them (one compiled program serves both)
    every = _theta(scenario, config, params, GROUPS if obstacle_params is not None else
                   tuple(g for g in GROUPS if g != "obstacle"), obstacle_params)
    tile = lambda x: jnp.broadcast_to(x, (m, *jnp.shape(x)))  # noqa: E731
    batch = {"scene": jax.tree.map(tile, scenario),
             "phase": jnp.full(m, obstacle_phase, flat.dtype),
             "theta": {**jax.tree.map(tile, every), **jax.vmap(unravel)(flat[None] + moves)}}
    J = np.asarray(_evaluate_items(batch, config, params, key, objective, predictor_config,
                                   chunk)).reshape(len(steps), 2, flat.size)
    fd = (J[:, 0] - J[:, 1]) / (2 * np.asarray(h)[:, None] * np.asarray(scale)[None, :])

    def by_row(v):  # in the rows' order (`derivative_rows`'s), which is not ravel_pytree's
        return [r["derivative"] for r in derivative_rows(theta, 1.0, unravel(jnp.asarray(v)))]

    fd_rows, scales = [by_row(f) for f in fd], by_row(scale)
    size = abs(result.value) if result.value != 0 else 1.0

    def close(a, b, s):
        a, b = a * s / size, b * s / size  # as elasticities
        return bool(abs(a - b) <= rtol * max(abs(a), abs(b)) + CHECK_ATOL)

    rows = []
    for i, row in enumerate(result.rows):
        s = scales[i]
        diffs = [r[i] for r in fd_rows]
        rows.append({**row, **{f"fd_{hi:.0e}": d for hi, d in zip(steps, diffs, strict=True)},
                     "smooth": close(diffs[0], diffs[1], s),
                     "agrees": row["derivative"] is not None
                     and close(row["derivative"], diffs[int(np.argmin(steps))], s)})
    return result._replace(rows=rows)


def check_summary(rows: list[dict]) -> dict:
    """Counts over `check`'s rows: parameters, smooth ones, and smooth ones whose gradient
    agrees with the differences."""
    smooth = [r for r in rows if r["smooth"]]
    return {"parameters": len(rows), "smooth": len(smooth),
            "smooth_and_agrees": sum(r["agrees"] for r in smooth)}
