"""The solver of the NMPC problem (`jaxnmpc.nmpc`): SQP with generalised Gauss-Newton steps on
forward sensitivities, an interior-point QP (`jaxnmpc.qp`) and an l1-merit line search.

`solve` is one pure function of arrays: it jits, vmaps across scenarios and differentiates (by
the implicit-function theorem at the KKT point, or through the unrolled iterations). Design and
measured choices: docs/nmpc.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc import nmpc, qp
from jaxnmpc.geometry import Obstacles
from jaxnmpc.nmpc import NMPCConfig, Prediction
from jaxnmpc.params import ArmParams

# Each iteration linearises the model once with forward sensitivities (8 tangents, one per
# voltage), builds the generalised Gauss-Newton QP (exact curvature of the outer functions of
# eq. (5), in tip and D_o space, which is positive semidefinite, chained through the Jacobians)
# with the constraints linearised, solves it by interior point and takes a step by an l1-merit
# line search over two trial lengths.


class SolveResult(NamedTuple):
    U: jax.Array  # (Nc, 4) optimal voltage moves [V]
    cost: jax.Array  # () cost (5) (plus the optional terms) at U
    violation: jax.Array  # () max constraint violation at U (rad/s or m)
    multipliers: jax.Array  # (Np, 9) velocity (8) and clearance (1) multipliers of c <= 0
    step_norm: jax.Array  # () max |QP step| of the last iteration, in half voltage ranges
    iterations: jax.Array  # () int32 SQP iterations (linearisations) made
    converged: jax.Array  # () bool: predicted relative decrease and scaled violation <= tol
    fallback: jax.Array  # () bool: non-finite input or result, U is the shifted warm start


STEP_LENGTHS = (1.0, 0.25)  # trial step lengths of the line search, one forward pass each
ARMIJO = 1e-4  # fraction of the model's predicted merit decrease that a step must achieve
DAMPING_GROWTH = 4.0  # Levenberg damping factor after a poor model (divided after a good one)
DAMPING_MIN = 1e-3  # the damping set by the first poor model, relative to the QP's diagonal
GOOD_MODEL, POOR_MODEL = 0.75, 0.25  # actual / predicted merit decrease that lowers, raises it
RIDGE = 1e-9  # added to the QP's diagonal, relative to its largest entry: a positive definite H
PENALTY_GROWTH = 10.0  # the l1 price's growth after a QP that kept a violation
PENALTY_MAX = 1e4  # its cap, relative to the first price (an infeasible QP keeps raising it)
SNAP = 1e-5  # voltages this close to a bound (in half voltage ranges) are put on it
ACTIVE_MULTIPLIER = 1e-6  # a constraint counts as active for the derivative above this [scaled]


class Problem(NamedTuple):
    """The data of one NMPC problem, besides the decision variables."""

    x0: jax.Array  # (8,) current state
    desired: jax.Array  # (Np, 3) desired tip positions [m]
    obstacles: Obstacles  # sphere centres (Np, S, 3), radii (S,) or (Np, S)


class _Linearisation(NamedTuple):
    c: jax.Array  # (Np, 9) constraints at U
    merit: jax.Array  # () l1 merit at U
    grad: jax.Array  # (n,) gradient of the cost, n = Nc * 4, in scaled voltages
    hess: jax.Array  # (n, n) Gauss-Newton Hessian of the cost, in scaled voltages
    jac_c: jax.Array  # (Np * 9, n) constraint Jacobian, in scaled voltages


class _SQPState(NamedTuple):
    U: jax.Array  # (Nc, 4) iterate [V]
    multipliers: jax.Array  # (Np, 9) of the last QP, for c <= 0 [cost per unit of c]
    damping: jax.Array  # () Levenberg damping of the QP, relative to its diagonal
    penalty: jax.Array  # () l1 price of one unit of scaled violation (merit and elastic QP)
    step_norm: jax.Array  # () max |step| of the last QP, in half voltage ranges
    iterations: jax.Array  # () int32 linearisations made
    done: jax.Array  # () bool: converged, the remaining iterations are no-ops


def _penalty(config: NMPCConfig) -> jax.Array:
    """() the first price of one unit of scaled violation: `merit_penalty` times the sum of the
    cost's weights, so that it scales with the multipliers when the weights are swept."""
    return config.merit_penalty * (config.Q + config.R + config.terminal_weight
                                   + config.move_weight)


def _merit(config: NMPCConfig, pred: Prediction, U, penalty) -> jax.Array:
    """The exact l1 merit: cost plus the penalty times the scaled constraint violation."""
    c = nmpc.constraints(config, pred) / nmpc.constraint_scale(config)[None, :]
    return nmpc.prediction_cost(config, pred, U) + penalty * jnp.sum(jnp.maximum(c, 0.0))


def _linearise(config: NMPCConfig, params: ArmParams, U, problem: Problem,
               penalty) -> _Linearisation:
    """One forward pass with forward sensitivities in all n voltages, and the GGN model."""
    n = U.size
    vs = jnp.tile(nmpc.voltage_scale(config), config.Nc)

    def outputs(U):
        pred = nmpc.predict(config, params, U, *problem)
        c = nmpc.constraints(config, pred)
        return (pred.tip, pred.do, c), (pred, c)

    # jacfwd, not a hand-written vmap of jvp: measured 2x faster here at B = 1
    (d_tip, d_do, d_c), (pred, c) = jax.jacfwd(outputs, has_aux=True)(U)
    # (n, ...) sensitivities to the scaled voltages u = U / vs
    to_scaled = lambda d: jnp.moveaxis(  # noqa: E731
        d.reshape(*d.shape[:-2], n) * vs.reshape((1,) * (d.ndim - 2) + (n,)), -1, 0)
    d_tip, d_do, dc = to_scaled(d_tip), to_scaled(d_do), to_scaled(d_c)
    # The tracking term tau(D_p) of each step is a cone in the tip error e: its exact curvature
    # along e is tiny, so a Newton step overshoots by ~1 m. Its model instead majorises
    # S = sqrt(|e|^2 + eps^2) by its tangent paraboloid (as iteratively reweighted least squares
    # does), curvature tau'/S on every axis plus tau'' along e: a step then lands on the target.
    weights = nmpc.step_weights(config, U.dtype)
    e = pred.tip - problem.desired
    S = jnp.sqrt(jnp.sum(e * e, axis=1) + config.dp_smoothing**2)  # (Np,)
    slope = weights * jnp.exp(pred.dp) / (jnp.exp(config.dp_max) - jnp.exp(config.dp_min))
    g_tip = (slope / S)[:, None] * e  # (Np, 3)
    eye = jnp.eye(3, dtype=U.dtype)[None]
    h_tip = (slope / S)[:, None, None] * eye + (slope / S**2)[:, None, None] * (
        e[:, :, None] * e[:, None, :])  # (Np, 3, 3), positive definite
    g_do = -config.R * jnp.exp(-pred.do) / (jnp.exp(-config.do_min) - jnp.exp(-config.do_max))
    h_do = -g_do  # the obstacle term is convex in D_o
    move = lambda u: nmpc.move_cost(config, (u * vs).reshape(U.shape))  # noqa: E731
    u0 = U.reshape(-1) / vs
    grad = (jnp.einsum("kjd,jd->k", d_tip, g_tip) + d_do @ g_do
            + jax.grad(move)(u0))
    hess = (jnp.einsum("kjd,jde,lje->kl", d_tip, h_tip, d_tip)
            + jnp.einsum("kj,j,lj->kl", d_do, h_do, d_do) + jax.hessian(move)(u0))
    return _Linearisation(c=c, merit=_merit(config, pred, U, penalty), grad=grad,
                          hess=0.5 * (hess + hess.T), jac_c=dc.reshape(n, -1).T)


def _qp_step(config: NMPCConfig, U, lin: _Linearisation, damping, penalty):
    """The SQP step: the GGN QP with the linearised constraints and the box (7), elastic in the
    constraints with the merit's penalty. Returns (step (Nc, 4) [V], QP solution)."""
    vs = jnp.tile(nmpc.voltage_scale(config), config.Nc)
    u = U.reshape(-1)
    diag = jnp.diag(lin.hess)
    H = lin.hess + jnp.diag(damping * diag + RIDGE * jnp.max(diag) + jnp.finfo(u.dtype).tiny)
    scale = jnp.tile(nmpc.constraint_scale(config), config.Np)
    sol = qp.solve(H, lin.grad, lin.jac_c, -lin.c.reshape(-1),
                   (jnp.tile(config.v_min, config.Nc) - u) / vs,
                   (jnp.tile(config.v_max, config.Nc) - u) / vs,
                   penalty / scale, config.qp_iterations)
    return (sol.x * vs).reshape(U.shape), sol


def _predicted_decrease(config: NMPCConfig, lin: _Linearisation, sol: qp.QPSolution, penalty):
    """m(0) - m(x) >= 0 of the QP's l1 model of the merit (the step minimises it)."""
    scale = jnp.tile(nmpc.constraint_scale(config), config.Np)
    c = lin.c.reshape(-1)
    model_violation = jnp.sum(jnp.maximum(c + lin.jac_c @ sol.x, 0.0) / scale)
    quad = lin.grad @ sol.x + 0.5 * sol.x @ lin.hess @ sol.x
    return (penalty * (jnp.sum(jnp.maximum(c, 0.0) / scale) - model_violation)
            - quad)


def _sqp_iteration(config: NMPCConfig, params: ArmParams, problem: Problem,
                   state: _SQPState) -> _SQPState:
    """Linearise at U, solve the QP, take the longest trial step that decreases the merit."""
    lo, hi = _box(config, state.U.dtype)
    lin = _linearise(config, params, state.U, problem, state.penalty)
    step, sol = _qp_step(config, state.U, lin, state.damping, state.penalty)
    decrease = jnp.maximum(_predicted_decrease(config, lin, sol, state.penalty), 0.0)
    lengths = jnp.asarray(STEP_LENGTHS, state.U.dtype)
    trials = jnp.clip(state.U[None] + lengths[:, None, None] * step[None], lo[None], hi[None])
    merits = jax.vmap(lambda U: _merit(config, nmpc.predict(config, params, U, *problem), U,
                                       state.penalty))(trials)
    ok = jnp.isfinite(merits) & (merits <= lin.merit - ARMIJO * lengths * decrease)
    # Levenberg-Marquardt control of the model's trust: the full step's actual against predicted
    # merit decrease (the Gauss-Newton model omits the curvature of the tip and D_o in U)
    ratio = (lin.merit - merits[0]) / jnp.maximum(decrease, jnp.finfo(decrease.dtype).tiny)
    damping = jnp.where(ratio > GOOD_MODEL, state.damping / DAMPING_GROWTH,
                        jnp.where(ratio < POOR_MODEL, jnp.maximum(state.damping * DAMPING_GROWTH,
                                                                  DAMPING_MIN), state.damping))
    violation = jnp.max(jnp.maximum(lin.c / nmpc.constraint_scale(config)[None, :], 0.0))
    # the QP kept a violation it could have removed only at a higher price: raise the price
    elastic = jnp.max(sol.t / jnp.tile(nmpc.constraint_scale(config), config.Np)) > config.tol
    penalty = jnp.where(elastic, jnp.minimum(PENALTY_GROWTH * state.penalty,
                                             PENALTY_MAX * _penalty(config)), state.penalty)
    return _SQPState(
        U=jnp.where(jnp.any(ok), trials[jnp.argmax(ok)], state.U),
        multipliers=sol.z.reshape(config.Np, 9), damping=damping, penalty=penalty,
        step_norm=jnp.max(jnp.abs(sol.x)), iterations=state.iterations + 1,
        done=(decrease <= config.tol * jnp.abs(lin.merit)) & (violation <= config.tol))


def _box(config: NMPCConfig, dtype):
    lo = jnp.broadcast_to(config.v_min, (config.Nc, 4)).astype(dtype)
    hi = jnp.broadcast_to(config.v_max, (config.Nc, 4)).astype(dtype)
    return lo, hi


def _lagrangian(config: NMPCConfig, params: ArmParams, U, problem: Problem, lam) -> jax.Array:
    pred = nmpc.predict(config, params, U, *problem)
    return nmpc.prediction_cost(config, pred, U) + jnp.sum(lam * nmpc.constraints(config, pred))


@jax.custom_jvp
def _at_solution(U, lam, data):
    """The identity on a KKT point U; its derivative is the implicit-function theorem's.

    At the returned U the gradient of the Lagrangian L = cost + lam . c vanishes on the voltages
    strictly inside the box (7), those at a bound stay there, and the strongly active velocity
    and clearance constraints (lam > 0) stay active. Differentiating these conditions gives the
    KKT system [H_ff J_Af^T; J_Af 0] [dU_f; dlam_A] = -[d(grad_f L); dc_A], with H the exact
    Hessian of L in U (docs/nmpc.md).
    """
    return U


@_at_solution.defjvp
def _at_solution_jvp(primals, tangents):
    U, lam, data = primals
    _, _, ddata = tangents
    config, params, problem = data
    n, m = U.size, lam.size

    def c_of(data, U):
        config, params, problem = data
        return nmpc.constraints(config, nmpc.predict(config, params, U, *problem)).reshape(-1)

    def grad_and_c(data):
        config, params, problem = data
        g = jax.grad(_lagrangian, argnums=2)(config, params, U, problem, lam)
        return g.reshape(-1), c_of(data, U)

    _, (dg, dc) = jax.jvp(grad_and_c, (data,), (ddata,))
    H = jax.hessian(_lagrangian, argnums=2)(config, params, U, problem, lam).reshape(n, n)
    J = jax.jacfwd(lambda U: c_of(data, U))(U).reshape(m, n)
    lo, hi = _box(config, U.dtype)
    u = U.reshape(-1)
    free = (u > lo.reshape(-1)) & (u < hi.reshape(-1))
    scale = jnp.tile(nmpc.constraint_scale(config), config.Np)
    active = lam.reshape(-1) * scale > ACTIVE_MULTIPLIER
    tiny = jnp.finfo(U.dtype).eps * (1.0 + jnp.max(jnp.abs(H)))
    K = jnp.block([
        [jnp.where(free[:, None] & free[None, :], 0.5 * (H + H.T), 0.0)
         + jnp.diag(jnp.where(free, 0.0, 1.0)),
         jnp.where(active[None, :] & free[:, None], J.T, 0.0)],
        [jnp.where(active[:, None] & free[None, :], J, 0.0),
         jnp.diag(jnp.where(active, -tiny, 1.0))],
    ])
    rhs = -jnp.concatenate([jnp.where(free, dg, 0.0), jnp.where(active, dc, 0.0)])
    dU = jnp.linalg.solve(K, rhs)[:n]
    return U, dU.reshape(U.shape)


def _shift(x):
    """The previous sample's moves (or multipliers), one step on, the last repeated."""
    return jnp.concatenate([x[1:], x[-1:]], axis=0)


def solve(config: NMPCConfig, params: ArmParams, x0, desired, obstacles,
          warm: SolveResult | None = None) -> SolveResult:
    """Minimise the cost over U subject to the box (7), the velocity bounds (8) and the optional
    clearance bound, by `config.iterations` SQP iterations (`config.iterations = 1` with a warm
    start is the real-time iteration).

    Args:
      config: controller settings. params: the model's arm parameters.
      x0: (8,) current state (q [rad], qd [rad/s]).
      desired: (Np, 3) desired tip positions at k+1..k+Np [m].
      obstacles: Obstacles whose sphere centres are (Np, S, 3) over the horizon, radii (S,) or
        (Np, S); boxes (B, ...) static.
      warm: the previous sample's result; its U (Nc, 4) and multipliers (Np, 9) are shifted by
        one move.

    Returns:
      SolveResult. Non-finite inputs or results return the (shifted) warm start with `fallback`
      set, never NaN. With `config.differentiation == "implicit"` derivatives reach U and cost by
      the implicit-function theorem at the KKT point, not the multipliers or the counters.
    """
    dtype = jnp.result_type(x0)
    warm = initial_guess(config, dtype) if warm is None else warm
    lo, hi = _box(config, dtype)
    U0 = jnp.clip(_shift(warm.U), lo, hi)
    U0 = jnp.where(jnp.all(jnp.isfinite(U0)), U0, 0.0)
    lam0 = jnp.where(jnp.all(jnp.isfinite(warm.multipliers)), _shift(warm.multipliers), 0.0)
    problem = Problem(x0, desired, obstacles)
    inputs_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in (
        x0, desired, obstacles.spheres.center)]))
    # iterate on safe stand-ins so that no NaN is ever produced, then fall back
    safe = jax.tree.map(lambda x: jnp.where(inputs_ok, x, jnp.zeros_like(x)), problem)
    implicit = config.differentiation == "implicit"
    # implicit: the iterations see constants, so autodiff traces nothing through them
    it_config, it_params, it_problem = (jax.lax.stop_gradient((config, params, safe))
                                        if implicit else (config, params, safe))
    init = _SQPState(
        U=U0, multipliers=lam0,
        damping=jnp.zeros((), dtype), penalty=_penalty(it_config).astype(dtype),
        step_norm=jnp.asarray(jnp.inf, dtype),
        iterations=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool))
    state = jax.lax.fori_loop(0, config.iterations, lambda _, s: jax.lax.cond(
        s.done, lambda s: s, lambda s: _sqp_iteration(it_config, it_params, it_problem, s), s),
        init)
    U = _snap_to_box(config, state.U)
    if implicit:
        U = _at_solution(U, state.multipliers, (config, params, safe))
    pred = nmpc.predict(config, params, U, *safe)
    J = nmpc.prediction_cost(config, pred, U)
    violation = jnp.max(jnp.maximum(nmpc.constraints(config, pred), 0.0))
    ok = inputs_ok & jnp.isfinite(J) & jnp.all(jnp.isfinite(U)) & jnp.all(
        jnp.isfinite(state.multipliers))
    return SolveResult(
        U=jnp.where(ok, U, U0), cost=jnp.where(ok, J, jnp.inf),
        violation=jnp.where(ok, violation, jnp.inf),
        multipliers=jnp.where(ok, state.multipliers, lam0), step_norm=state.step_norm,
        iterations=state.iterations, converged=ok & state.done, fallback=~ok)


def _snap_to_box(config: NMPCConfig, U):
    """Voltages within SNAP of a bound put on it: the interior-point QP approaches a bound but
    never reaches it, and the derivative holds voltages at a bound fixed."""
    lo, hi = _box(config, U.dtype)
    tol = SNAP * nmpc.voltage_scale(config)[None, :]
    return jnp.where(U <= lo + tol, lo, jnp.where(U >= hi - tol, hi, U))


def initial_guess(config: NMPCConfig, dtype=None) -> SolveResult:
    """A zero-voltage 'previous result' to warm-start the first solve."""
    dtype = dtype or jnp.result_type(float)
    z = jnp.zeros((), dtype)
    return SolveResult(
        U=jnp.zeros((config.Nc, 4), dtype), cost=z, violation=z,
        multipliers=jnp.zeros((config.Np, 9), dtype), step_norm=z,
        iterations=jnp.zeros((), jnp.int32), converged=jnp.zeros((), bool),
        fallback=jnp.zeros((), bool))
