"""The solver of the NMPC problem (`jaxnmpc.nmpc`): SQP with generalised Gauss-Newton steps on
forward sensitivities, an interior-point QP (`jaxnmpc.qp`), second-order corrections of the
step and Levenberg-Marquardt control of it.

`solve` is `initial_context`, one loop of `sqp_iteration`, `_finish` (the shape of MuJoCo
MJX's solver): one pure function of arrays that jits, vmaps across scenarios and
differentiates (by the implicit-function theorem at the KKT point, or through the unrolled
iterations). Design and measured choices: docs/nmpc.md.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from jaxnmpc import nmpc, qp
from jaxnmpc._pytree import all_finite
from jaxnmpc.geometry import Obstacles, link_distances
from jaxnmpc.nmpc import NMPCConfig, Prediction
from jaxnmpc.params import ArmParams

__all__ = ["ACTIVE_MULTIPLIER", "ARMIJO", "Context", "CONVERGED", "DAMPING_FAIR",
           "DAMPING_GROWTH", "DAMPING_MIN", "DAMPING_SHRINK", "DAMPING_TRUSTED",
           "DECREASE_ULPS", "evaluate", "Evaluation", "FALLBACK", "GOOD_MODEL",
           "INFEASIBLE", "initial_context", "initial_guess", "kkt_matrix", "LANE_SHARE",
           "lanes", "Linearisation", "linearise", "MERIT_ULPS", "merit_value",
           "MIN_LANES", "NO_TEST", "pair_derivatives", "PENALTY_GROWTH", "PENALTY_MAX",
           "POOR_MODEL", "Problem", "problem_scales", "qp_data", "qp_step", "RIDGE",
           "RUNNING", "Scales", "second_order_correction", "SHIFTED", "SINGULAR_KKT",
           "SMALL_DECREASE", "SMALL_STEP", "SNAP", "SOLUTION", "solve", "SolveResult",
           "sqp_iteration", "STALLED", "STATUS", "term_model", "TESTS"]

# Each iteration tries the last QP's step and its second-order correction (one more QP): a
# forward pass at each gives its merit, and one forward pass with forward sensitivities in the
# 8 voltages at the better one gives the merit that accepts or rejects it and, if accepted, the
# next linearisation. Then the QP is solved at the (new or kept) point, and its step decides
# whether the solve is done. No separate line-search passes.

# SolveResult.status
RUNNING = 0  # the iteration budget ran out first: U is the best plan seen (`_better`)
CONVERGED = 1  # certified: a stationary point of the problem within tol (`_status`, `test`)
INFEASIBLE = 2  # a stationary point of the elastic problem at the largest penalty, violated
FALLBACK = 3  # non-finite input or result: U is the shifted warm start
# the model can predict no decrease the merit could resolve, but the point is not certified
# (the step was damped, or the constraints violated below the largest price): nothing is
# certified, U is the best plan seen
STALLED = 4
# not certified, and no plan tried after the shifted warm start was better (less violation,
# or as little and less cost): U is that shifted plan (the previous sample's, one move on)
SHIFTED = 5
STATUS = ("running", "converged", "infeasible", "fallback", "stalled", "shifted")

# SolveResult.test: which test certified a CONVERGED solve
NO_TEST = 0  # not certified
SMALL_STEP = 1  # the next SQP step moves no voltage by more than tol half ranges
SMALL_DECREASE = 2  # the next step would lower the merit by at most `decrease_tol` of it
TESTS = ("none", "step", "decrease")

# A batch of B solves under vmap computes max(MIN_LANES, B / LANE_SHARE) instances per SQP pass
# (`lanes`, `_converge_batched`; measured in docs/nmpc.md)
LANE_SHARE = 8
MIN_LANES = 4


class SolveResult(NamedTuple):
    U: jax.Array  # (Nc, 4) voltage moves [V]: the certified point, or the best plan seen
    cost: jax.Array  # () cost (5) (plus the optional terms) at U
    violation: jax.Array  # () max constraint violation at U (rad/s or m)
    warm_violation: jax.Array  # () the same of the shifted warm start (rad/s or m)
    multipliers: jax.Array  # (Np, 8 + P) velocity (8) and pair clearance (P) multipliers
    step_norm: jax.Array  # () max |SQP step| at the last iterate, in half voltage ranges
    iterations: jax.Array  # () int32 SQP steps tried (each one linearisation and two QPs)
    status: jax.Array  # () int32, one of STATUS
    test: jax.Array  # () int32, one of TESTS: what certified a CONVERGED solve
    # () bool: the implicit derivative's KKT matrix at U was singular, so the derivative taken
    # is that of a regularised system (`kkt_matrix`). Set only where an implicit derivative is
    # taken (jvp, grad): False in a run that is not differentiated, and with "unrolled"
    regularised: jax.Array

    @property
    def converged(self) -> jax.Array:
        """() bool: ended at a certified stationary point of the constrained problem."""
        return self.status == CONVERGED

    @property
    def fallback(self) -> jax.Array:
        """() bool: non-finite input or result; U is the shifted warm start."""
        return self.status == FALLBACK


ARMIJO = 1e-4  # fraction of the model's predicted merit decrease that a step must achieve
# a step is also accepted when the merit rises by at most this many ulps of the merit: in
# float32 the merit cannot see a step along the cost's flat directions (condition ~1e6 here),
# but the gradient that chose the step can
MERIT_ULPS = 8.0
DAMPING_GROWTH = 4.0  # Levenberg damping factor after a poor model or a rejected step
DAMPING_SHRINK = 16.0  # its divisor after a good model
DAMPING_FAIR = 2.0  # its divisor after a model between poor and good
# the QP's predicted decrease below this many ulps of the merit: nothing measurable is left
DECREASE_ULPS = 16.0
DAMPING_MIN = 0.25  # the damping set by the first poor model, relative to the QP's diagonal
DAMPING_TRUSTED = 1.0  # a step below tol certifies stationarity only under at most this damping
GOOD_MODEL, POOR_MODEL = 0.75, 0.25  # actual / predicted merit decrease that lowers, raises it
RIDGE = 1e-9  # added to the QP's diagonal, relative to its largest entry: a positive definite H
PENALTY_GROWTH = 10.0  # the l1 price's growth after a QP that kept a violation
PENALTY_MAX = 1e4  # its cap, relative to the first price (an infeasible QP keeps raising it)
SNAP = 1e-5  # voltages this close to a bound (in half voltage ranges) are put on it
SINGULAR_KKT = 1e-6  # Levenberg term of a singular implicit-derivative system, relative
ACTIVE_MULTIPLIER = 1e-6  # a constraint counts as active for the derivative above this [scaled]
# the name of an implicit solve's final iterate for `jax.checkpoint` policies: the derivative
# treats it as a constant, so a caller that saves it never runs the iterations again backward
SOLUTION = "nmpc_solution"


class Problem(NamedTuple):
    """The data of one NMPC problem, besides the decision variables."""

    x0: jax.Array  # (8,) current state
    desired: jax.Array  # (Np, 3) desired tip positions [m]
    obstacles: Obstacles  # sphere centres (Np, S, 3), radii (S,) or (Np, S)


class Scales(NamedTuple):
    """Loop-invariant units and bounds, tiled to the flat decision vector once per solve."""

    voltage: jax.Array  # (n,) half the voltage range [V]: u = U / voltage
    constraint: jax.Array  # (m,) the natural unit of each constraint (rad/s, m)
    lo: jax.Array  # (Nc, 4) voltage bounds [V]
    hi: jax.Array  # (Nc, 4)
    penalty: jax.Array  # () the first l1 price of one unit of scaled violation
    forgiven: jax.Array  # () scaled violation per row the merit does not price (merit_slack tol)


class Linearisation(NamedTuple):
    cost: jax.Array  # () cost at U
    c: jax.Array  # (m,) constraints at U, m = Np * (8 + P)
    grad: jax.Array  # (n,) gradient of the cost, n = Nc * 4, in scaled voltages
    hess: jax.Array  # (n, n) Gauss-Newton Hessian of the cost, in scaled voltages
    jac_c: jax.Array  # (m, n) constraint Jacobian, in scaled voltages


class Evaluation(NamedTuple):
    """A plan's cost and constraints without derivatives (what the merit and `_better` read)."""

    cost: jax.Array  # ()
    c: jax.Array  # (m,)


class _Step(NamedTuple):
    """The QP's answer at the current iterate."""

    x: jax.Array  # (n,) step in scaled voltages
    z: jax.Array  # (m,) multipliers of c <= 0
    decrease: jax.Array  # () the merit decrease the QP's model predicts, >= 0
    elastic: jax.Array  # () bool: the QP kept a violation it could remove at a higher price


class _Best(NamedTuple):
    """The best plan evaluated so far: least excess violation, then least cost (`_better`)."""

    U: jax.Array  # (Nc, 4) [V]
    excess: jax.Array  # () scaled violation above tol, >= 0
    cost: jax.Array  # ()
    warm: jax.Array  # () bool: it is the shifted warm start


class Context(NamedTuple):
    U: jax.Array  # (Nc, 4) iterate [V]
    lin: Linearisation  # the model at U
    step: _Step  # the QP at U under `damping` and `penalty`
    damping: jax.Array  # () Levenberg damping of the QP, relative to its diagonal
    penalty: jax.Array  # () l1 price of one unit of scaled violation (merit and elastic QP)
    iterations: jax.Array  # () int32 steps tried
    status: jax.Array  # () int32: RUNNING until the solve stops
    test: jax.Array  # () int32: the test that certified it (TESTS)
    best: _Best  # the best plan evaluated, accepted or not
    warm_violation: jax.Array  # () max violation of the shifted warm start (rad/s or m)


def problem_scales(config: NMPCConfig, dtype, rows: int) -> Scales:
    """The scales of a problem with `rows` constraint rows per horizon step."""
    return Scales(
        voltage=jnp.tile(nmpc.voltage_scale(config), config.Nc).astype(dtype),
        constraint=jnp.tile(nmpc.constraint_scale(config, rows - nmpc.VELOCITY_ROWS),
                            config.Np).astype(dtype),
        lo=jnp.broadcast_to(config.v_min, (config.Nc, 4)).astype(dtype),
        hi=jnp.broadcast_to(config.v_max, (config.Nc, 4)).astype(dtype),
        # merit_penalty times the sum of the cost's weights: the price then follows the
        # multipliers when the weights are swept
        penalty=(config.merit_penalty * sum(getattr(config, w) for w in nmpc.WEIGHTS)
                 ).astype(dtype),
        forgiven=(config.merit_slack * config.tol).astype(dtype))


def _predict(config: NMPCConfig, params: ArmParams, U, problem: Problem) -> Prediction:
    return nmpc.predict(config, params, U, x0=problem.x0, desired=problem.desired,
                        obstacles=problem.obstacles)


def evaluate(config: NMPCConfig, params: ArmParams, U, problem: Problem) -> Evaluation:
    """The cost and constraints of the plan U (Nc, 4): one forward pass, no sensitivities."""
    pred = _predict(config, params, U, problem)
    return Evaluation(cost=nmpc.prediction_cost(config, pred, U),
                      c=nmpc.constraints(config, pred).reshape(-1))


def _violation(lin: Linearisation | Evaluation, scales: Scales) -> jax.Array:
    """(m,) the scaled violation of each constraint, >= 0."""
    return jnp.maximum(lin.c / scales.constraint, 0.0)


def _priced_violation(c, scales: Scales) -> jax.Array:
    """() the violation the merit prices: each row's scaled violation beyond `forgiven`."""
    return jnp.sum(jnp.maximum(c / scales.constraint - scales.forgiven, 0.0))


def merit_value(lin: Linearisation | Evaluation, scales: Scales, penalty) -> jax.Array:
    """The l1 merit: cost plus the penalty times the priced constraint violation."""
    return lin.cost + penalty * _priced_violation(lin.c, scales)


def term_model(config: NMPCConfig, term: nmpc.CostTerm, r, J, w=None
               ) -> tuple[jax.Array, jax.Array]:
    """One cost term's gradient (n,) and Gauss-Newton model (n, n) in the decision variables,
    from its residual r (rows, d) and the residual's Jacobian J (n, rows, d): J^T grad value
    and J^T curvature J, each row by its weight w (rows,) (default `nmpc.term_weights`)."""
    w = nmpc.term_weights(config, term, r.dtype) if w is None else w
    value = lambda r: term.value(config, r)  # noqa: E731
    curvature = jax.hessian(value) if term.curvature is None else (
        lambda r: term.curvature(config, r))
    g = w[:, None] * jax.vmap(jax.grad(value))(r)
    h = w[:, None, None] * jax.vmap(curvature)(r)
    return jnp.einsum("krd,rd->k", J, g), jnp.einsum("krd,rde,lre->kl", J, h, J)


def _shared(terms) -> dict:
    """The cost's terms grouped by (residual, value, curvature): those differ only in their
    rows' weights (Q and the terminal weight on the tracking term), so each group is one
    residual's Jacobian and one model with the summed row weights."""
    groups = {}
    for t in terms:
        groups.setdefault((t.residual, t.value, t.curvature), []).append(t)
    return groups


def pair_derivatives(params: ArmParams, states, problem: Problem):
    """The gradient (Np, P, 4) and Hessian (Np, P, 4, 4) of each link-obstacle distance in the
    joints at each predicted state (states (Np, 8)), forward over forward."""
    Np = states.shape[0]

    def at(q, j):
        def gradient(q):
            return jax.jacfwd(lambda q: link_distances(
                params, q, problem.obstacles.at(j)).reshape(-1))(q)
        def with_aux(q):  # one call: two made two copies of the geometry's forward mode
            g = gradient(q)
            return g, g

        return jax.jacfwd(with_aux, has_aux=True)(q)

    hess, grad = jax.vmap(at)(states[:, :4], jnp.arange(Np))
    return grad, hess


def _clearance_curvature(config: NMPCConfig, params: ArmParams, pred: Prediction, d_q,
                         problem: Problem, lam) -> jax.Array:
    """(n, n) the curvature of the clearance in the joints that the GGN model omits, weighted by
    its coefficient in the Lagrangian: the cost's slope in D_o (the terms on `nmpc.clearance`,
    R avoid'(D_o)) times the Hessian of the soft minimum D_o, and -lam_p times each pair's
    distance Hessian (the pair bounds)."""
    g, h = pair_derivatives(params, pred.states, problem)
    tau = config.clearance_temperature
    w = jax.nn.softmax(-pred.pairs / tau, axis=-1)  # (Np, P) d D_o / d pair
    g_do = jnp.einsum("jp,jpa->ja", w, g)
    h_do = (jnp.einsum("jp,jpab->jab", w, h)
            - (jnp.einsum("jp,jpa,jpb->jab", w, g, g) - g_do[:, :, None] * g_do[:, None, :]) / tau)
    coef = sum(nmpc.term_weights(config, t, pred.do.dtype)
               * jax.vmap(jax.grad(lambda do, t=t: t.value(config, do[None])))(pred.do)
               for t in nmpc.COST_TERMS if t.residual is nmpc.clearance)
    bound = (config.clearance_constraint > 0) & nmpc.step_mask(config)[:, None]  # off past N_p
    lam_pairs = jnp.where(bound, lam.reshape(config.Np, -1)[:, nmpc.VELOCITY_ROWS:], 0.0)
    hq = coef[:, None, None] * h_do - jnp.einsum("jp,jpab->jab", lam_pairs, h)
    return jnp.einsum("kja,jab,ljb->kl", d_q, hq, d_q)

def linearise(config: NMPCConfig, params: ArmParams, U, problem: Problem,
               scales: Scales, lam) -> Linearisation:
    """One forward pass with forward sensitivities in all n voltages, and the model: the GGN
    Hessian of the cost plus the curvature of the clearance in the joints, weighted by its
    coefficient in the Lagrangian with the multipliers lam (m,) of the last QP.

    Without that curvature the model misses what bends the arm round an obstacle: along an
    active clearance bound the GGN steps converged linearly (docs/nmpc.md). Where it makes the
    model indefinite, the GGN Hessian alone is the model (taking the eigenvalues' absolute
    values instead: no better in the closed loop, worse from cold starts; docs/nmpc.md)."""
    n = U.size

    groups = list(_shared(nmpc.COST_TERMS).values())

    def outputs(U):
        pred = _predict(config, params, U, problem)
        c = nmpc.constraints(config, pred)
        residuals = tuple(terms[0].residual(config, pred, U) for terms in groups)
        return (residuals, c, pred.states[:, :4]), (pred, c, residuals)

    # jacfwd, not a hand-written vmap of jvp: measured 2x faster here at B = 1
    (d_res, d_c, d_q), (pred, c, residuals) = jax.jacfwd(outputs, has_aux=True)(U)
    # (n, ...) sensitivities to the scaled voltages u = U / voltage
    to_scaled = lambda d: jnp.moveaxis(  # noqa: E731
        d.reshape(*d.shape[:-2], n) * scales.voltage.reshape((1,) * (d.ndim - 2) + (n,)), -1, 0)
    d_c, d_q = to_scaled(d_c), to_scaled(d_q)
    models = [term_model(config, terms[0], r, to_scaled(d),
                         sum(nmpc.term_weights(config, t, r.dtype) for t in terms))
              for terms, r, d in zip(groups, residuals, d_res, strict=True)]
    grad = sum(g for g, _ in models)
    hess = sum(h for _, h in models)
    # with the clearance's own curvature where that keeps the model positive definite
    full = hess + _clearance_curvature(config, params, pred, d_q, problem, lam)
    ridge = RIDGE * jnp.max(jnp.diag(hess)) * jnp.eye(n, dtype=hess.dtype)
    hess = jnp.where(all_finite(jnp.linalg.cholesky(full + ridge)), full, hess)
    return Linearisation(cost=nmpc.prediction_cost(config, pred, U), c=c.reshape(-1),
                          grad=grad, hess=0.5 * (hess + hess.T), jac_c=d_c.reshape(n, -1).T)


def qp_data(U, lin: Linearisation, scales: Scales, damping, penalty) -> tuple:
    """The arguments (H, g, G, h, lo, hi, nu) of `qp.solve` for the SQP step at U (Nc, 4):
    the model under Levenberg `damping` and a ridge, the linearised constraints elastic at the
    l1 `penalty`, the box (7) as bounds on the step, all in scaled voltages."""
    u = U.reshape(-1)
    diag = jnp.diag(lin.hess)
    H = lin.hess + jnp.diag(damping * diag + RIDGE * jnp.max(diag) + jnp.finfo(u.dtype).tiny)
    return (H, lin.grad, lin.jac_c, -lin.c, (scales.lo.reshape(-1) - u) / scales.voltage,
            (scales.hi.reshape(-1) - u) / scales.voltage, penalty / scales.constraint)


def qp_step(config: NMPCConfig, U, lin: Linearisation, scales: Scales, damping,
            penalty) -> _Step:
    """The SQP step: the GGN QP with the linearised constraints and the box (7), elastic in the
    constraints with the merit's penalty, and the merit decrease its l1 model predicts."""
    # only reverse mode through the iterations needs the QP's fixed count: the implicit
    # derivative never passes its loop, and forward mode passes a while loop
    sol = qp.solve(*qp_data(U, lin, scales, damping, penalty), config.qp_iterations,
                   *_kept(config, scales.constraint.size // config.Np),
                   stop_when_held=config.differentiation != "unrolled")
    model_violation = _priced_violation(lin.c + lin.jac_c @ sol.x, scales)
    quad = lin.grad @ sol.x + 0.5 * sol.x @ lin.hess @ sol.x
    decrease = penalty * (_priced_violation(lin.c, scales) - model_violation) - quad
    return _Step(x=sol.x, z=sol.z, decrease=jnp.maximum(decrease, 0.0),
                 elastic=jnp.max(sol.t / scales.constraint) > config.tol)


def _status(config: NMPCConfig, lin: Linearisation, step: _Step, scales: Scales, damping,
            penalty) -> tuple[jax.Array, jax.Array]:
    """(status, test) of the iterate: CONVERGED when its scaled violation is at most tol and,
    under a trusted damping, the QP's step moves no voltage by more than tol (SMALL_STEP) or
    would lower the merit by at most `config.decrease_tol` of it (SMALL_DECREASE): tolerances of the
    problem, the same in either precision. INFEASIBLE when so (or nothing resolvable is left)
    but violated at the largest penalty; STALLED when the predicted decrease is below the
    merit's resolution but nothing is certified; else RUNNING."""
    merit = merit_value(lin, scales, penalty)
    trusted = damping <= DAMPING_TRUSTED
    small_step = trusted & (jnp.max(jnp.abs(step.x)) <= config.tol)
    small_decrease = trusted & (step.decrease <= config.decrease_tol * jnp.abs(merit))
    unresolved = step.decrease <= DECREASE_ULPS * jnp.finfo(merit.dtype).eps * jnp.abs(merit)
    feasible = jnp.max(_violation(lin, scales)) <= config.tol
    priced_out = penalty >= PENALTY_MAX * scales.penalty
    certified = feasible & (small_step | small_decrease)
    stationary = small_step | small_decrease | unresolved
    status = jnp.where(certified, CONVERGED, jnp.where(
        stationary & priced_out, INFEASIBLE, jnp.where(unresolved, STALLED, RUNNING)))
    test = jnp.where(certified, jnp.where(small_step, SMALL_STEP, SMALL_DECREASE), NO_TEST)
    return status.astype(jnp.int32), test.astype(jnp.int32)


def _damped(ctx: Context, ratio) -> jax.Array:
    """Levenberg-Marquardt control of the model's trust by the step's actual over predicted
    merit decrease (the Gauss-Newton model omits the curvature of the tip and D_o in U). A fair
    model still lowers the damping: held there, the steps along the arm's nearly free
    self-motion stay short and the solve creeps (docs/nmpc.md)."""
    return jnp.where(ratio > GOOD_MODEL, ctx.damping / DAMPING_SHRINK,
                     jnp.where(ratio < POOR_MODEL,
                               jnp.maximum(ctx.damping * DAMPING_GROWTH, DAMPING_MIN),
                               ctx.damping / DAMPING_FAIR))


def _priced(ctx: Context, scales: Scales) -> jax.Array:
    """The l1 price, raised when the QP kept a violation it could have removed at a higher
    one (capped: an infeasible problem would raise it for ever)."""
    return jnp.where(ctx.step.elastic, jnp.minimum(PENALTY_GROWTH * ctx.penalty,
                                                   PENALTY_MAX * scales.penalty), ctx.penalty)


def _excess(config: NMPCConfig, lin: Linearisation | Evaluation, scales: Scales) -> jax.Array:
    """() the scaled violation above tol, >= 0; inf where the model is not finite."""
    excess = jnp.maximum(jnp.max(_violation(lin, scales)) - config.tol, 0.0)
    return jnp.where(jnp.isfinite(excess) & jnp.isfinite(lin.cost), excess, jnp.inf)


def _better(excess, cost, best: _Best) -> jax.Array:
    """() bool: a plan of this excess violation and cost is better than the best so far:
    less violation first (a plan within tol counts as none), then less cost."""
    return (excess < best.excess) | ((excess == best.excess) & (cost < best.cost))


def second_order_correction(config: NMPCConfig, params: ArmParams, problem: Problem,
                            scales: Scales, ctx: Context, c):
    """(U (Nc, 4), the QP's multipliers (m,)): the trial of ctx.step corrected for the
    constraints' curvature (Nocedal and Wright, Sec. 18.3). The QP at ctx.U again, its
    linearised constraints' constant replaced by what the trial left over their linearisation,
    c(trial) - J step, with c (m,) the trial's constraints: the corrected step holds an active
    nonlinear bound to second order, where the plain step's violation makes the merit reject it
    or doubt the model (ratios near 0.6, docs/nmpc.md)."""
    H, g, G, _, lo, hi, nu = qp_data(ctx.U, ctx.lin, scales, ctx.damping, ctx.penalty)
    sol = qp.solve(H, g, G, -(c - ctx.lin.jac_c @ ctx.step.x), lo, hi, nu,
                   config.qp_iterations, *_kept(config, scales.constraint.size // config.Np),
                   stop_when_held=config.differentiation != "unrolled")
    return _trial(ctx, sol.x, scales), sol.z


def _trial(ctx: Context, x, scales: Scales) -> jax.Array:
    """(Nc, 4) the plan ctx.U moved by the scaled step x (n,), within the box."""
    return jnp.clip(ctx.U + (x * scales.voltage).reshape(ctx.U.shape), scales.lo, scales.hi)


def _candidate(config: NMPCConfig, lin: Linearisation | Evaluation, scales: Scales, U,
               best: _Best, warm, considered=True) -> _Best:
    """The best plan after considering U, of cost and constraints `lin` (where `considered`)."""
    excess = _excess(config, lin, scales)
    return jax.tree.map(functools.partial(jnp.where, considered & _better(excess, lin.cost, best)),
                        _Best(U=U, excess=excess, cost=lin.cost, warm=warm), best)


def sqp_iteration(config: NMPCConfig, params: ArmParams, problem: Problem, scales: Scales,
             ctx: Context) -> Context:
    """Try the QP's step and its second-order correction (a forward pass at each), keep the one
    of more merit decrease and linearise there, accept or reject it on the l1 merit, then solve
    the QP at the resulting iterate. The first pass (`initial_context`, a zero step from the
    warm start) is always accepted: it is the model and QP at the warm start, in the loop's one
    copy of the linearisation and the QP rather than a second. Every trial, accepted or not,
    is a candidate for the best plan."""
    first = ctx.iterations < 0
    merit = merit_value(ctx.lin, scales, ctx.penalty)
    plain = _trial(ctx, ctx.step.x, scales)
    plain_eval = evaluate(config, params, plain, problem)
    # the first pass has no model yet (zeros): its correction, discarded, solves a unit QP,
    # finite, so that no derivative through it meets an empty model
    unit = ctx.lin._replace(hess=jnp.eye(ctx.U.size, dtype=ctx.U.dtype))
    base = ctx._replace(lin=jax.tree.map(functools.partial(jnp.where, first), unit, ctx.lin))
    corrected, corrected_z = second_order_correction(config, params, problem, scales, base,
                                                     plain_eval.c)
    corrected_eval = evaluate(config, params, corrected, problem)
    best = _candidate(config, plain_eval, scales, plain, ctx.best, first)
    best = _candidate(config, corrected_eval, scales, corrected, best, jnp.zeros((), bool),
                      considered=~first)
    plain_actual, corrected_actual = (merit - merit_value(e, scales, ctx.penalty)
                                      for e in (plain_eval, corrected_eval))
    use = (~first & jnp.isfinite(corrected_actual)
           & ~(jnp.isfinite(plain_actual) & (plain_actual >= corrected_actual)))
    trial = jnp.where(use, corrected, plain)
    lin = linearise(config, params, trial, problem, scales,
                    jnp.where(use, corrected_z, ctx.step.z))
    actual = merit - merit_value(lin, scales, ctx.penalty)
    noise = MERIT_ULPS * jnp.finfo(merit.dtype).eps * jnp.abs(merit)
    accept = first | (jnp.isfinite(actual) & (actual >= ARMIJO * ctx.step.decrease - noise))
    # a decrease below the merit's resolution says nothing of the model: trust it
    ratio = jnp.where(ctx.step.decrease > noise,
                      actual / jnp.maximum(ctx.step.decrease, jnp.finfo(merit.dtype).tiny), 1.0)
    damping = jnp.where(first, ctx.damping,
                        jnp.where(accept, _damped(ctx, ratio),
                                  jnp.maximum(ctx.damping * DAMPING_GROWTH, DAMPING_MIN)))
    penalty = _priced(ctx, scales)
    warm_violation = jnp.where(first, jnp.max(jnp.maximum(lin.c, 0.0)), ctx.warm_violation)
    U = jnp.where(accept, trial, ctx.U)
    lin = jax.tree.map(lambda new, old: jnp.where(accept, new, old), lin, ctx.lin)
    step = qp_step(config, U, lin, scales, damping, penalty)
    status, test = _status(config, lin, step, scales, damping, penalty)
    return Context(U=U, lin=lin, step=step, damping=damping, penalty=penalty,
                    iterations=ctx.iterations + 1, status=status, test=test, best=best,
                    warm_violation=warm_violation)


def initial_context(scales: Scales, U0, lam0) -> Context:
    """The loop's first context: at the warm start (moves U0 (Nc, 4), multipliers lam0
    (Np, 8 + P)) with a zero step, no model yet (zeros, never used: `sqp_iteration` accepts its
    first pass) and `iterations` -1, so that the first pass is the model and QP at U0 and
    counts no SQP step."""
    n, m = U0.size, lam0.size
    zero = jnp.zeros((), U0.dtype)
    inf = jnp.full((), jnp.inf, U0.dtype)
    lin = Linearisation(cost=zero, c=jnp.zeros(m, U0.dtype), grad=jnp.zeros(n, U0.dtype),
                         hess=jnp.zeros((n, n), U0.dtype), jac_c=jnp.zeros((m, n), U0.dtype))
    step = _Step(x=jnp.zeros(n, U0.dtype), z=lam0.reshape(-1), decrease=zero,
                 elastic=jnp.zeros((), bool))
    return Context(U=U0, lin=lin, step=step, damping=zero, penalty=scales.penalty,
                    iterations=jnp.full((), -1, jnp.int32),
                    status=jnp.asarray(RUNNING, jnp.int32), test=jnp.asarray(NO_TEST, jnp.int32),
                    best=_Best(U=U0, excess=inf, cost=inf, warm=jnp.ones((), bool)),
                    warm_violation=inf)


class _Data(NamedTuple):
    """What the solution depends on, besides U and the multipliers."""

    config: NMPCConfig
    params: ArmParams
    problem: Problem


@jax.custom_jvp
def _at_solution(U, lam, data: _Data):
    """(U, regularised): the identity on a KKT point U; its derivative is the implicit-function
    theorem's. `regularised` () bool is False here and, where the derivative is taken, whether
    its KKT matrix was singular and regularised (`kkt_matrix`).

    At the returned U the gradient of the Lagrangian L = cost + lam . c vanishes on the voltages
    strictly inside the box (7), those at a bound stay there, and the strongly active velocity
    and clearance constraints (lam > 0) stay active. Differentiating these conditions gives the
    KKT system [H_ff J_Af^T; J_Af 0] [dU_f; dlam_A] = -[d(grad_f L); dc_A], with H the exact
    Hessian of L in U (docs/nmpc.md).
    """
    return U, jnp.zeros((), bool)


@_at_solution.defjvp
def _at_solution_jvp(primals, tangents):
    U, lam, data = primals
    _, _, ddata = tangents
    n, m = U.size, lam.size

    def grad_and_c(data: _Data, U):
        """(n,) the Lagrangian's gradient in U and (m,) the constraints, from one prediction:
        forward mode in the 8 voltages, so nothing for a reverse-mode caller to transpose but
        a forward program (docs/cache.md: compile time)."""
        def lagrangian(U):
            pred = _predict(data.config, data.params, U, data.problem)
            c = nmpc.constraints(data.config, pred).reshape(-1)
            return nmpc.prediction_cost(data.config, pred, U) + jnp.sum(lam.reshape(-1) * c), c

        g, c = jax.jacfwd(lagrangian, has_aux=True)(U)
        return g.reshape(-1), c

    # the KKT matrix's blocks (H the exact Hessian of L, J the constraints' Jacobian) and, as
    # the aux, the data's tangents: one second-order copy of the prediction for both (two
    # compiled 30% longer; the unused third-order term XLA removes, and a vmap over ddata
    # batches the tangents alone, not H: docs/cache.md)
    def with_data_tangent(U):
        return jax.jvp(lambda data: grad_and_c(data, U), (data,), (ddata,))

    (H, J), (dg, dc) = jax.jacfwd(with_data_tangent, has_aux=True)(U)
    H, J = H.reshape(n, n), J.reshape(m, n)
    scales = problem_scales(data.config, U.dtype, lam.shape[-1])
    u = U.reshape(-1)
    free = (u > scales.lo.reshape(-1)) & (u < scales.hi.reshape(-1))
    free = free & _kept(data.config, lam.shape[-1])[0]  # the moves past N_c: identity rows
    active = lam.reshape(-1) * scales.constraint > ACTIVE_MULTIPLIER
    K, regularised = kkt_matrix(H, J, free, active)
    rhs = -jnp.concatenate([jnp.where(free, dg, 0.0), jnp.where(active, dc, 0.0)])
    dU = jnp.linalg.solve(K, rhs)[:n]
    return (U, regularised), (dU.reshape(U.shape), np.zeros((), jax.dtypes.float0))


def kkt_matrix(H, J, free, active) -> tuple[jax.Array, jax.Array]:
    """(n + m, n + m) the implicit derivative's KKT matrix on the free voltages and the active
    constraints (identity rows elsewhere), regularised where it is singular; and () bool
    whether it was.

    At a strict local minimum with independent active constraints the matrix is nonsingular;
    at a degenerate point (dependent active rows, an indefinite reduced Hessian, a solve the
    budget stopped short) it may not be, and its solve would be NaN, in reverse mode too (the
    transposed solve runs on a zero cotangent). So it is tested in the primal, and a singular
    one gets a Levenberg term, SINGULAR_KKT relative to its largest entry: a finite derivative
    of a nearby well-posed problem.
    """
    H = jnp.where(jnp.isfinite(H), 0.5 * (H + H.T), 0.0)
    J = jnp.where(jnp.isfinite(J), J, 0.0)
    big = 1.0 + jnp.max(jnp.abs(H))
    tiny = jnp.finfo(H.dtype).eps * big

    def assemble(mu):
        return jnp.block([
            [jnp.where(free[:, None] & free[None, :], H, 0.0)
             + jnp.diag(jnp.where(free, mu, 1.0)),
             jnp.where(active[None, :] & free[:, None], J.T, 0.0)],
            [jnp.where(active[:, None] & free[None, :], J, 0.0),
             jnp.diag(jnp.where(active, -jnp.maximum(tiny, mu), 1.0))],
        ])

    K = assemble(0.0)
    probe = jnp.linalg.solve(K, jnp.ones(K.shape[0], K.dtype))
    well_posed = all_finite(probe) & (jnp.max(jnp.abs(probe)) * tiny < 1.0)
    return jnp.where(well_posed, K, assemble(SINGULAR_KKT * big)), ~well_posed


def _shift(x, used):
    """The previous sample's moves (or multipliers), one step on, the last repeated: the last
    of the first `used` rows (() traced count; None: all rows)."""
    n = x.shape[0]
    return x[nmpc.held_index(n, used, n, start=1)]


def _kept(config: NMPCConfig, rows: int):
    """(n,) and (m,) bool, the variables and constraint rows (`rows` per horizon step) that
    take part in the QP: the first N_c moves and N_p steps."""
    return (jnp.repeat(nmpc.move_mask(config), 4),
            jnp.repeat(nmpc.step_mask(config), rows))


def _running(config: NMPCConfig, ctx: Context) -> jax.Array:
    """() bool: the solve goes on (no stationary point recognised, budget left)."""
    return (ctx.status == RUNNING) & (ctx.iterations < config.iterations)


def _pass(data: _Data, ctx: Context) -> Context:
    """One SQP iteration of one instance (`sqp_iteration` on the data it sees)."""
    scales = problem_scales(data.config, ctx.U.dtype, ctx.step.z.size // data.config.Np)
    return sqp_iteration(data.config, data.params, data.problem, scales, ctx)


@jax.custom_batching.custom_vmap
def _converge(data: _Data, ctx: Context) -> Context:
    """Iterate one instance until it stops (`_running`). Under `vmap` see `_converge_batched`:
    each instance takes the same steps, but a batch no longer runs every instance to its
    slowest one's count."""
    return jax.lax.while_loop(functools.partial(_running, data.config), functools.partial(
        _pass, data), ctx)


def lanes(batch: int) -> int:
    """How many instances one batched SQP pass computes, for a batch of `batch` solves: a
    LANE_SHARE-th of it, at least MIN_LANES (or the whole batch if smaller)."""
    return max(min(batch, MIN_LANES), -(-batch // LANE_SHARE))


@_converge.def_vmap
def _converge_batched(axis_size, in_batched, data: _Data, ctx: Context):
    """The batch's loop: each pass gathers up to `lanes(axis_size)` instances still running,
    takes one SQP iteration of each, and scatters them back, until none runs.

    A `while_loop` over the vmapped iteration would run every instance until the batch's
    slowest stops (a `cond` under vmap computes both branches): on the Monte-Carlo scenes a
    batch of 256 paid all 13 passes at every sample where its instances need 4.3 on average
    (docs/nmpc.md). Packing the running instances into fewer lanes pays for about the passes
    taken. The instances' own steps are unchanged: an instance's iteration depends on its own
    data and context alone, and one never gathered is left as it is."""
    data, ctx = jax.tree.map(
        lambda x, batched: x if batched else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
        (data, ctx), tuple(in_batched))
    width = lanes(axis_size)
    running = jax.vmap(functools.partial(_running, data.config))
    step = jax.vmap(_pass)

    def body(ctx: Context) -> Context:
        # the first `width` running instances; past them, an index the scatter drops
        index = jnp.nonzero(running(ctx), size=width, fill_value=axis_size)[0]
        take = lambda x: x[jnp.minimum(index, axis_size - 1)]  # noqa: E731
        new = step(jax.tree.map(take, data), jax.tree.map(take, ctx))
        return jax.tree.map(lambda x, y: x.at[index].set(y, mode="drop"), ctx, new)

    out = jax.lax.while_loop(lambda c: jnp.any(running(c)), body, ctx)
    return out, jax.tree.map(lambda _: True, out)


def _loop(data: _Data, ctx: Context) -> Context:
    """Iterate until a stationary point is recognised or `config.iterations` steps are tried.
    A `while_loop` when nothing differentiates through it (`_converge`); a plain one for
    forward mode through it ("forward": JAX 0.10's jvp of `_converge`'s batching rule fails
    an internal assertion; under vmap it runs to the batch's slowest instance); a fixed-length
    loop of skipped no-ops for reverse mode ("unrolled": under vmap it computes every pass
    for every instance)."""
    if data.config.differentiation == "implicit":
        return _converge(data, ctx)
    if data.config.differentiation == "forward":
        return jax.lax.while_loop(functools.partial(_running, data.config),
                                  functools.partial(_pass, data), ctx)
    return jax.lax.fori_loop(0, data.config.iterations + 1, lambda _, c: jax.lax.cond(
        c.status == RUNNING, functools.partial(_pass, data), lambda c: c, c), ctx)


def solve(config: NMPCConfig, params: ArmParams, x0, desired, obstacles,
          warm: SolveResult | None = None) -> SolveResult:
    """Minimise the cost over U subject to the box (7), the velocity bounds (8) and the optional
    clearance bound (one row per link-obstacle pair), by at most `config.iterations` SQP steps
    (`config.iterations = 1` with a warm start is the real-time iteration).

    Args:
      config: controller settings.
      params: the model's arm parameters.
      x0: (8,) current state (q [rad], qd [rad/s]).
      desired: (Np, 3) desired tip positions at k+1..k+Np [m].
      obstacles: Obstacles whose sphere centres are (Np, S, 3) over the horizon, radii (S,) or
        (Np, S); boxes (K, ...) static.
      warm: the previous sample's result; its U (Nc, 4) and multipliers (Np, 8 + P), P the
        link-obstacle pairs (`nmpc.pair_count`), are shifted by one move.

    Returns:
      SolveResult: the certified point (status CONVERGED), else the best plan the solve
      evaluated, least violation first and least cost second (status SHIFTED when that is the
      shifted warm start). Non-finite inputs or results return the shifted warm start with
      status FALLBACK, never NaN. With `config.differentiation == "implicit"` derivatives
      reach U and cost by the implicit-function theorem at the KKT point, not the multipliers
      or counters.
    """
    dtype = jnp.result_type(x0)
    rows = nmpc.constraint_rows(obstacles)
    warm = initial_guess(config, dtype, pairs=rows - nmpc.VELOCITY_ROWS) if warm is None else warm
    if jnp.shape(warm.multipliers) != (config.Np, rows):
        raise ValueError(f"warm.multipliers: expected shape {(config.Np, rows)} (Np, 8 + P for "
                         f"{obstacles.count} obstacle slots), got {jnp.shape(warm.multipliers)}")
    scales = problem_scales(config, dtype, rows)
    U0 = jnp.clip(_shift(warm.U, config.moves_used), scales.lo, scales.hi)
    U0 = jnp.where(jnp.all(jnp.isfinite(U0)), U0, 0.0)
    lam0 = jnp.where(jnp.all(jnp.isfinite(warm.multipliers)),
                     _shift(warm.multipliers, config.steps_used), 0.0)
    lam0 = jnp.where(nmpc.step_mask(config)[:, None], lam0, 0.0)  # no multiplier past N_p
    problem = Problem(x0, desired, obstacles)
    inputs_ok = all_finite(x0, desired, obstacles.spheres.center)
    # iterate on safe stand-ins so that no NaN is ever produced, then fall back
    safe = jax.tree.map(lambda x: jnp.where(inputs_ok, x, jnp.zeros_like(x)), problem)
    data = _Data(config, params, safe)
    implicit = config.differentiation == "implicit"
    # implicit: the iterations see constants, so autodiff traces nothing through them
    # (the warm start too: the solution does not depend on where the iterations began, and no
    # tangent may enter the while_loop, which reverse mode cannot pass)
    seen, seen_U0, seen_lam0 = (jax.lax.stop_gradient((data, U0, lam0)) if implicit
                                else (data, U0, lam0))  # what the iterations see
    ctx = _loop(seen, initial_context(problem_scales(seen.config, dtype, rows), seen_U0, seen_lam0))
    if implicit:  # a constant of the derivative: a checkpointed caller saves it, never solves twice
        ctx = jax.tree.map(lambda x: checkpoint_name(x, SOLUTION), ctx)
    return _finish(data, ctx, U0, lam0, inputs_ok)


def _finish(data: _Data, ctx: Context, U0, lam0, inputs_ok) -> SolveResult:
    """The result: the certified iterate, else the best plan seen; snapped onto the box,
    implicitly differentiable, and the shifted warm start where anything is not finite."""
    config = data.config
    converged = ctx.status == CONVERGED
    shifted = ~converged & ctx.best.warm & (ctx.iterations > 0)
    status = jnp.where(shifted, SHIFTED, ctx.status)
    U = _snap_to_box(config, jnp.where(converged, ctx.U, ctx.best.U))
    lam = ctx.step.z.reshape(config.Np, -1)
    regularised = jnp.zeros((), bool)
    if config.differentiation == "implicit":
        U, regularised = _at_solution(U, lam, data)
    cost, c = evaluate(config, data.params, U, data.problem)
    violation = jnp.max(jnp.maximum(c, 0.0))
    ok = inputs_ok & all_finite(cost, U, lam)
    return SolveResult(
        U=jnp.where(ok, U, U0), cost=jnp.where(ok, cost, jnp.inf),
        violation=jnp.where(ok, violation, jnp.inf),
        warm_violation=jnp.where(inputs_ok, ctx.warm_violation, jnp.inf),
        multipliers=jnp.where(ok, lam, lam0), step_norm=jnp.max(jnp.abs(ctx.step.x)),
        iterations=ctx.iterations, status=jnp.where(ok, status, FALLBACK).astype(jnp.int32),
        test=jnp.where(ok, ctx.test, NO_TEST),
        regularised=ok & regularised)  # a fallback's derivative is the warm start's


def _snap_to_box(config: NMPCConfig, U):
    """Voltages within SNAP of a bound put on it: the interior-point QP approaches a bound but
    never reaches it, and the derivative holds voltages at a bound fixed."""
    lo, hi = (jnp.broadcast_to(b, U.shape).astype(U.dtype) for b in (config.v_min, config.v_max))
    tol = SNAP * nmpc.voltage_scale(config)[None, :]
    return jnp.where(U <= lo + tol, lo, jnp.where(U >= hi - tol, hi, U))


def initial_guess(config: NMPCConfig, dtype=None, pairs: int = 0) -> SolveResult:
    """A zero-voltage 'previous result' to warm-start the first solve of a problem with `pairs`
    link-obstacle pairs per horizon step (`nmpc.pair_count`)."""
    dtype = dtype or jnp.result_type(float)
    z = jnp.zeros((), dtype)
    return SolveResult(
        U=jnp.zeros((config.Nc, 4), dtype), cost=z, violation=z, warm_violation=z,
        multipliers=jnp.zeros((config.Np, nmpc.VELOCITY_ROWS + pairs), dtype), step_norm=z,
        iterations=jnp.zeros((), jnp.int32), status=jnp.asarray(RUNNING, jnp.int32),
        test=jnp.asarray(NO_TEST, jnp.int32), regularised=jnp.zeros((), bool))
