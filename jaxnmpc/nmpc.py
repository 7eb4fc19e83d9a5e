"""The NMPC problem of the paper's Secs. 3 and 5: its settings (`NMPCConfig`), the prediction
over the horizon, cost (5) and constraints (7)-(8) over the N_c voltage moves.

`jaxnmpc.solver` minimises this cost. Design and measured choices: docs/nmpc.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import dynamics
from jaxnmpc._pytree import leaf, leaf_fields, pytree_dataclass, static, static_fields
from jaxnmpc._validate import concrete
from jaxnmpc.geometry import MOVING_LINKS, Obstacles, link_distances, soft_min
from jaxnmpc.kinematics import forward_kinematics, jacobian
from jaxnmpc.params import JOINTS, SAMPLING_PERIOD, ArmParams

__all__ = ["avoid_term", "avoidance_value", "between_moves", "clearance", "constraint_rows",
           "constraint_scale", "constraints", "cost", "COST_TERMS", "CostTerm", "DIFFERENTIATION",
           "every_step", "held_index", "JOINT_VECTORS", "last_step", "MARGIN_RULES", "move_mask",
           "moves", "NMPCConfig", "pair_count", "predict", "Prediction", "prediction_cost",
           "SCALARS", "self_motion", "SELF_MOTION_DAMPING", "smoothed_distance", "SOFT_ONLY",
           "squared", "STATIC", "step_mask", "term_weights", "tip_error", "track_term",
           "tracking_curvature", "tracking_value", "velocity_scale", "VELOCITY_ROWS",
           "VOLTAGE_BOUND", "voltage_change", "voltage_scale", "WEIGHTS"]

MARGIN_RULES = ("max", "conformal")  # the prediction margin's bound (`controller`)
DIFFERENTIATION = ("implicit", "unrolled", "forward")
SOFT_ONLY = dict(R=0.1, clearance_constraint=0.0, prediction_margin=0.0, self_motion_weight=0.0)
VOLTAGE_BOUND = 24.0  # [V] |V| of eq. (7) in the paper
VELOCITY_ROWS = 8  # per horizon step: the velocity bounds (8), upper then lower
# [m] the self-motion term's pseudo-inverse damping: the tip Jacobian's smallest singular value
# is 0.12 m or more at both paper start poses and 200 draws of `random_scenes`' start pose, so a
# row-space component is priced by at most 0.7%; smooth where J loses rank
SELF_MOTION_DAMPING = 1e-2


@pytree_dataclass
class NMPCConfig:
    """Controller settings. Shapes and iteration counts are static (a change recompiles); every
    number a user may sweep or differentiate is a traced leaf (a change does not).

    Attributes:
      Np, Nc: prediction and control horizons (N_c <= N_p); moves beyond N_c repeat the last.
      iterations: SQP steps at most (each one linearisation and two QPs, the step's and its
        second-order correction's, after the first pair at the warm start); 1 with a warm
        start is the real-time iteration (RTI). A solve stops
        at the first recognised stationary point (under vmap each instance at its own).
      qp_iterations: interior-point iterations of each QP subproblem (jaxnmpc/qp.py).
      substeps: RK4 substeps of the prediction model per sampling period.
      differentiation: how derivatives pass through `solve`: "implicit" (the implicit-function
        theorem at the returned solution; cheap to compile and to store), "unrolled" (through
        every iteration, in either mode: fixed-length loops) or "forward" (the same iterations
        and derivative as "unrolled", in while loops that stop with the solve: forward mode
        only, `jax.jvp`, `jax.jacfwd`; reverse mode raises JAX's while-loop error). docs/nmpc.md.
      T: sampling period [s]; static, as the scene it must equal is sampled at it (one config
        per period; a change recompiles, and it is never traced, swept or differentiated).
      Q, R: weights of the tracking and obstacle terms of eq. (5).
      dp_min, dp_max, do_min, do_max: normalisation ranges of eq. (5) [m].
      v_min, v_max: (4,) voltage bounds of eq. (7) [V].
      qd_min, qd_max: (4,) joint-velocity bounds of eq. (8) [rad/s], on every predicted state.
      d_safe: [m] clearance bound of the optional hard constraint D_o >= d_safe.
      clearance_constraint: 1.0 turns that constraint on, 0.0 off (traced, so it sweeps).
      move_weight: weight of sum |(V(k+j) - V(k+j-1)) / h|^2, h half the voltage range
        (move suppression; paper: 0). A small weight makes the redundant arm's nearly free
        self-motion well posed and certifies more solves, at a price in tracking that kept
        it off the preset (docs/nmpc.md).
      self_motion_weight: weight of sum |q'_null / h|^2 over the predicted states, q'_null the
        part of the joint velocity that moves no tip (`self_motion`), h half the velocity range
        (paper: no such term). It damps the redundant arm's nearly free self-motion without
        pricing the tip's motion: at the preset's 0.05 it certifies 99.2% of the float64
        Monte-Carlo solves where 0 certifies 98%; from 0.06-0.07 the moving target's arm
        stays short of its target for 15 s (docs/nmpc.md, "Damping the self-motion").
      terminal_weight: extra weight on the last step's tracking term (paper: 0).
      clearance_temperature: soft-min temperature of D_o [m] (docs/geometry.md).
      dp_smoothing: eps [m] of D_p = sqrt(|e|^2 + eps^2) - eps, differentiable at e = 0.
      merit_penalty: price of the scaled constraint violation in the l1 merit function and the
        elastic QP, relative to the sum of the cost's weights (`WEIGHTS`; it must exceed every
        scaled multiplier for the merit to be exact; too large a price rejects good steps).
      merit_slack: the scaled violation per constraint row that the merit leaves unpriced, in
        units of tol (0, the default: the exact l1 merit). At 1 the merit prices only what the
        certificate would refuse, so a step along an active nonlinear bound is not damped for
        the second-order violation its linearisation cannot see: more solves certified, but a
        closed loop less smooth in its parameters; docs/nmpc.md.
      tol: convergence tolerance: a solve is certified (CONVERGED) when its scaled constraint
        violation (`constraint_scale`) is at most tol and, under a trusted damping, its next SQP
        step moves no voltage by more than tol half voltage ranges or would decrease the merit
        by at most `decrease_tol` of it: the same test in either precision.
      decrease_tol: the predicted merit decrease, relative to the merit, below which a feasible
        iterate is certified (about 16 ulps of float32: a float32 merit resolves no less; a
        smaller value there ends such solves STALLED, uncertified). docs/nmpc.md.
      prediction_margin: 1.0 grows each predicted sphere at step j by a bound on its
        predictor's lead-j error (so the bound reads D_o >= d_safe + margin_j for that
        sphere), 0.0 does not; traced. Applied by `controller.horizon_obstacles`; docs/nmpc.md.
      margin_rule: which bound: "max", the largest lead-j error of the predictor's recent
        scored samples (e_j); "conformal", its online conformal bound q_j at level
        1 - `PredictorConfig.miscoverage` (docs/conformal.md).
      margin_cap: [m] the largest margin e_j applied (a predictor that has just lost its object
        would otherwise push the arm away by its whole error).
      reach_steps: with the margin on, the horizon steps j <= reach_steps of each sphere bound
        it by its reach instead of its forecast: held at its last measurement, grown by j
        times the largest step per sample it was measured at (uncapped), so that the next
        samples' bound holds against any turn no faster than that (docs/conformal.md: at 2
        no collision on the adversarial scenes, where 1 and 0, the forecast alone, left some;
        on smooth random motions 2 costs 2.3x the tracking error of 0).
      obstacle_speed: [m/s] the speed a sphere is assumed capable of until two measurements
        have measured its own (a sphere seen once, then hidden, is grown at this speed while
        the margin is on): set it to your obstacles' top speed (default 0.15: above the
        fastest motion of `scenarios.adversarial_scenes`, 14 cm/s).
      steps_used, moves_used: () traced horizons N_p <= Np and N_c <= Nc of a problem padded
        to the static Np and Nc, so that one compiled program serves several horizons
        (`sweep.horizons`): the steps past N_p cost nothing and constrain nothing, the moves
        past N_c are held at the last one and the solver leaves them alone. None (default):
        Np and Nc themselves. docs/sweeps.md.
    """

    Np: int = static(5, minimum=1)
    Nc: int = static(2, minimum=1)
    iterations: int = static(20, minimum=1)
    qp_iterations: int = static(12, minimum=1)
    substeps: int = static(1, minimum=1)
    differentiation: str = static("implicit", choices=DIFFERENTIATION)
    margin_rule: str = static("max", choices=MARGIN_RULES)
    T: float = static(SAMPLING_PERIOD, positive=True)
    Q: jax.Array = leaf(1.0, shape=(), nonnegative=True)
    R: jax.Array = leaf(0.05, shape=(), nonnegative=True)
    dp_min: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    dp_max: jax.Array = leaf(2.4, shape=())
    do_min: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    do_max: jax.Array = leaf(1.2, shape=())
    v_min: jax.Array = leaf((-VOLTAGE_BOUND,) * 4, shape=JOINTS)
    v_max: jax.Array = leaf((VOLTAGE_BOUND,) * 4, shape=JOINTS)
    qd_min: jax.Array = leaf((-np.deg2rad(400.0),) * 4, shape=JOINTS)
    qd_max: jax.Array = leaf((np.deg2rad(400.0),) * 4, shape=JOINTS)
    d_safe: jax.Array = leaf(0.02, shape=())
    clearance_constraint: jax.Array = leaf(1.0, shape=(), nonnegative=True)
    move_weight: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    self_motion_weight: jax.Array = leaf(0.05, shape=(), nonnegative=True)
    terminal_weight: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    clearance_temperature: jax.Array = leaf(0.005, shape=(), positive=True)
    dp_smoothing: jax.Array = leaf(1e-3, shape=(), nonnegative=True)
    merit_penalty: jax.Array = leaf(2.0, shape=(), positive=True)
    merit_slack: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    tol: jax.Array = leaf(1e-4, shape=(), nonnegative=True)
    decrease_tol: jax.Array = leaf(2e-6, shape=(), nonnegative=True)
    prediction_margin: jax.Array = leaf(0.0, shape=(), nonnegative=True)
    margin_cap: jax.Array = leaf(0.05, shape=(), nonnegative=True)
    reach_steps: jax.Array = leaf(2.0, shape=(), nonnegative=True)
    obstacle_speed: jax.Array = leaf(0.15, shape=(), nonnegative=True)
    steps_used: jax.Array = leaf(None, shape=())
    moves_used: jax.Array = leaf(None, shape=())

    def __post_init__(self):
        if self.Nc > self.Np:
            raise ValueError(f"NMPCConfig.Nc: must be <= Np = {self.Np}, got {self.Nc}")
        if (self.steps_used is None) != (self.moves_used is None):
            raise ValueError("NMPCConfig.steps_used: give steps_used and moves_used together")
        used = [concrete(self.steps_used), concrete(self.moves_used)]
        if used[0] is not None and used[1] is not None:
            if not (1 <= used[1] <= used[0] <= self.Np and used[1] <= self.Nc
                    and used[0] == np.round(used[0]) and used[1] == np.round(used[1])):
                raise ValueError(f"NMPCConfig.steps_used: need whole numbers 1 <= moves_used "
                                 f"<= steps_used <= Np = {self.Np} and moves_used <= Nc = "
                                 f"{self.Nc}, got {used[0]}, {used[1]}")
        for lo, hi in (("v_min", "v_max"), ("qd_min", "qd_max"), ("dp_min", "dp_max"),
                       ("do_min", "do_max")):
            a, b = (concrete(getattr(self, n)) for n in (lo, hi))
            if a is not None and b is not None and not np.all(a < b):
                raise ValueError(f"NMPCConfig.{lo}: must be < {hi}, got {a.tolist()} >= "
                                 f"{b.tolist()}")

    @classmethod
    def paper(cls, **overrides) -> NMPCConfig:
        """The settings `jaxnmpc paper` runs: T = 0.5 s, N_p = 5, N_c = 2, |V| <= 24 V,
        |qd| <= 400 deg/s, eq. (5) ranges, and this project's choices where the paper gives none
        (docs/nmpc.md): Q = 1, R = 0.05, a budget of 20 SQP iterations, the hard clearance
        bound D_o >= d_safe = 2 cm and the self-motion damping (`self_motion_weight` 0.05)."""
        return cls(**overrides)

    @classmethod
    def soft_only(cls, **overrides) -> NMPCConfig:
        """The paper's formulation alone: obstacles enter only through the R term of eq. (5)
        (R = 0.1, no hard clearance bound, no self-motion damping)."""
        return cls(**{**SOFT_ONLY, **overrides})

    def astype(self, dtype) -> NMPCConfig:
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


# The kinds of field, as the class declares them: static (a change recompiles), traced (4,)
# per-joint bounds, and traced scalars, the numbers that sweeps, sensitivities and tuning may
# change without recompiling.
STATIC = static_fields(NMPCConfig)
JOINT_VECTORS = leaf_fields(NMPCConfig, shape=JOINTS)
SCALARS = leaf_fields(NMPCConfig, shape=())


class Prediction(NamedTuple):
    states: jax.Array  # (Np, 8) predicted (q, qd)
    tip: jax.Array  # (Np, 3) predicted end-effector
    tip_error: jax.Array  # (Np, 3) tip - desired [m]
    dp: jax.Array  # (Np,) D_p
    do: jax.Array  # (Np,) smooth D_o (the soft minimum of `pairs`), the cost's clearance
    pairs: jax.Array  # (Np, P) each link-obstacle distance [m], P = `pair_count`; FAR if empty
    jacobian: jax.Array  # (Np, 3, 4) d tip / d q at each predicted state [m/rad]


def pair_count(obstacles: Obstacles) -> int:
    """P, the link-obstacle pairs of each horizon step: links 2-4 times the obstacle slots."""
    return MOVING_LINKS * obstacles.count


def constraint_rows(obstacles: Obstacles) -> int:
    """The rows of `constraints` per horizon step: 8 velocity bounds and one clearance bound
    per link-obstacle pair."""
    return VELOCITY_ROWS + pair_count(obstacles)


# Every problem is a padded one: its horizons N_p <= Np and N_c <= Nc are `steps_used` and
# `moves_used`, traced, or (None) the static Np and Nc themselves, whose masks below are
# constants that XLA folds away (an unpadded program is the one it always was).

def _first(n: int, used) -> jax.Array:
    """(n,) bool, the first `used` of n: a constant when `used` is None (all)."""
    if used is None:
        return np.ones(n, bool)
    return jnp.arange(n, dtype=jnp.result_type(used)) < used


def step_mask(config: NMPCConfig) -> jax.Array:
    """(Np,) bool, the horizon steps the problem uses (j < N_p)."""
    return _first(config.Np, config.steps_used)


def move_mask(config: NMPCConfig) -> jax.Array:
    """(Nc,) bool, the moves the problem decides (i < N_c)."""
    return _first(config.Nc, config.moves_used)


def held_index(n: int, used, size: int, start: int = 0) -> jax.Array:
    """(size,) int32 rows start .. start + size - 1 of n, each at most the last of the first
    `used` (() traced count; None: all n): the last used row held past the end."""
    last = n - 1 if used is None else jnp.asarray(used).astype(jnp.int32) - 1
    return jnp.minimum(jnp.arange(start, start + size, dtype=jnp.int32), last)


def moves(config: NMPCConfig, U: jax.Array) -> jax.Array:
    """The N_p applied voltages: (Nc, 4) -> (Np, 4), the last of the N_c moves held (eq. 4)."""
    return U[held_index(config.Nc, config.moves_used, config.Np)]


def predict(config: NMPCConfig, params: ArmParams, U, x0, desired, obstacles) -> Prediction:
    """Roll the model over the horizon and evaluate the distances of eq. (5).

    Args:
      as for `cost`: U (Nc, 4) [V], x0 (8,), desired (Np, 3) [m], obstacles over the horizon.

    Returns:
      Prediction: states (Np, 8) at k+1..k+Np, tip (Np, 3) [m], D_p (Np,) smoothed [m], the
      soft-min clearance D_o (Np,) [m] and each link-obstacle distance (Np, P) [m].
    """
    states = dynamics.rollout(params, x0, moves(config, U), config.T, config.substeps)
    tip = jax.vmap(forward_kinematics, (None, 0))(params, states[:, :4])
    jac = jax.vmap(jacobian, (None, 0))(params, states[:, :4])
    e = tip - desired
    pairs = jax.vmap(lambda q, j: link_distances(params, q, obstacles.at(j)).reshape(
        -1))(states[:, :4], jnp.arange(config.Np))
    dp = jax.vmap(lambda e: smoothed_distance(config, e))(e)
    return Prediction(states=states, tip=tip, tip_error=e, dp=dp,
                      do=soft_min(pairs, config.clearance_temperature), pairs=pairs,
                      jacobian=jac)


def smoothed_distance(config: NMPCConfig, e) -> jax.Array:
    """D_p = sqrt(|e|^2 + eps^2) - eps of one tip error e (3,) [m]: |e|, differentiable at 0."""
    eps = config.dp_smoothing
    return jnp.sqrt(jnp.sum(e * e) + eps**2) - eps


def track_term(config: NMPCConfig, dp):
    """The normalised tracking term of eq. (5), elementwise."""
    return (jnp.exp(dp) - jnp.exp(config.dp_min)) / (
        jnp.exp(config.dp_max) - jnp.exp(config.dp_min))


def avoid_term(config: NMPCConfig, do):
    """The normalised obstacle term of eq. (5), elementwise."""
    return (jnp.exp(-do) - jnp.exp(-config.do_max)) / (
        jnp.exp(-config.do_min) - jnp.exp(-config.do_max))


def voltage_scale(config: NMPCConfig) -> jax.Array:
    """(4,) half the voltage range [V]: the unit of the move term and of the solver's steps."""
    return 0.5 * (config.v_max - config.v_min)


def velocity_scale(config: NMPCConfig) -> jax.Array:
    """(4,) half the joint-velocity range [rad/s]: the unit of the self-motion term and of the
    velocity bounds' violation."""
    return 0.5 * (config.qd_max - config.qd_min)


# --- the cost: a list of weighted terms ---------------------------------------------------------

class CostTerm(NamedTuple):
    """One weighted term of the cost: `weight * sum_i value(r_i)` over the rows r_i of a
    residual of the prediction that `rows` keeps. Everything that must know the cost's terms
    reads them off `COST_TERMS`: the cost itself, the solver's gradient and Gauss-Newton model
    (`solver.linearise`), the merit's price and the tuner's invariance (docs/nmpc.md).

    Fields:
      weight: the NMPCConfig field that scales the term (a traced scalar >= 0, so sweeps,
        sensitivities and tuning reach it).
      residual(config, pred, U) -> (rows, d): what the term penalises, smooth in U (Nc, 4).
      value(config, r) -> (): the penalty of one row r (d,).
      rows(config) -> (rows,) bool: the rows that count (a padded problem's used steps, the
        last step, ...).
      curvature(config, r) -> (d, d): the Gauss-Newton model of value's Hessian in r, positive
        semi-definite; None: value's exact Hessian (then value must be convex).
    """

    weight: str
    residual: Callable
    value: Callable
    rows: Callable
    curvature: Callable | None = None


def tip_error(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    """(Np, 3) the tip's error from the desired path [m]."""
    return pred.tip_error


def clearance(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    """(Np, 1) the smooth clearance D_o [m]."""
    return pred.do[:, None]


def voltage_change(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    """(Nc - 1, 4) each move's change from the last, in half voltage ranges."""
    return jnp.diff(U, axis=0) / voltage_scale(config)[None, :]


def self_motion(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    """(Np, 4) each predicted joint velocity's self-motion, in half velocity ranges h: the part
    of q' / h that moves no tip, q' / h - J^T (J J^T + damping^2 I)^-1 J q' / h, with J the
    tip's Jacobian (3, 4) at that state. The 4-joint arm has one such direction at a pose (the
    null space of J); the damping keeps the term smooth where J loses rank."""
    qd = pred.states[:, 4:] / velocity_scale(config)[None, :]
    J = pred.jacobian
    gram = (jnp.einsum("jia,jka->jik", J, J)
            + SELF_MOTION_DAMPING**2 * jnp.eye(3, dtype=J.dtype)[None])
    tip_rate = jnp.einsum("jia,ja->ji", J, qd)
    return qd - jnp.einsum("jia,ji->ja", J, jnp.linalg.solve(gram, tip_rate[..., None])[..., 0])


def tracking_value(config: NMPCConfig, e) -> jax.Array:
    return track_term(config, smoothed_distance(config, e))


def tracking_curvature(config: NMPCConfig, e) -> jax.Array:
    """(3, 3) the model of the tracking term's curvature in the tip error e (3,). The term is a
    cone in e: its exact curvature along e is tiny, so a Newton step overshoots by ~1 m. The
    model majorises rho = sqrt(|e|^2 + eps^2) by its tangent paraboloid (as iteratively
    reweighted least squares does), curvature tau'/rho on every axis plus tau'' along e: a step
    then lands on the target. It exceeds the exact Hessian by tau' e e^T / rho^3 >= 0."""
    dp = smoothed_distance(config, e)
    rho = dp + config.dp_smoothing
    d1 = jax.grad(lambda dp: track_term(config, dp))(dp)
    d2 = jax.grad(jax.grad(lambda dp: track_term(config, dp)))(dp)
    return (d1 / rho) * jnp.eye(3, dtype=e.dtype) + (d2 / rho**2) * jnp.outer(e, e)


def avoidance_value(config: NMPCConfig, r) -> jax.Array:
    return avoid_term(config, r[0])


def squared(config: NMPCConfig, r) -> jax.Array:
    return jnp.sum(r * r)


def every_step(config: NMPCConfig) -> jax.Array:
    """(Np,) the horizon steps the problem uses (all but those past N_p)."""
    return step_mask(config)


def last_step(config: NMPCConfig) -> jax.Array:
    """(Np,) the last step the problem uses."""
    used = config.Np if config.steps_used is None else config.steps_used
    return jnp.arange(config.Np, dtype=jnp.result_type(used)) == used - 1


def between_moves(config: NMPCConfig) -> jax.Array:
    """(Nc - 1,) the changes between moves the problem decides."""
    return move_mask(config)[1:]


COST_TERMS = (
    CostTerm("Q", tip_error, tracking_value, every_step, tracking_curvature),  # eq. (5)
    CostTerm("terminal_weight", tip_error, tracking_value, last_step, tracking_curvature),
    CostTerm("R", clearance, avoidance_value, every_step),  # eq. (5)
    CostTerm("move_weight", voltage_change, squared, between_moves),  # move suppression
    CostTerm("self_motion_weight", self_motion, squared, every_step),  # null-space damping
)
WEIGHTS = tuple(term.weight for term in COST_TERMS)  # the weights' NMPCConfig fields


def term_weights(config: NMPCConfig, term: CostTerm, dtype) -> jax.Array:
    """(rows,) each row's weight in the cost: the term's weight where `rows` keeps it, else 0."""
    w = jnp.asarray(getattr(config, term.weight), dtype)
    return jnp.where(term.rows(config), w, jnp.zeros((), dtype))


def prediction_cost(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    """The cost of a prediction made with the moves U (Nc, 4): the sum of `COST_TERMS` (eq. (5),
    plus the self-motion, move-suppression and terminal terms); scalar."""
    total = jnp.zeros((), pred.dp.dtype)
    for term in COST_TERMS:
        r = term.residual(config, pred, U)
        values = jax.vmap(lambda row, term=term: term.value(config, row))(r)
        total = total + jnp.sum(term_weights(config, term, r.dtype) * values)
    return total


def constraints(config: NMPCConfig, pred: Prediction) -> jax.Array:
    """c(U) <= 0: velocity bounds (8) on every predicted state and the optional clearance bound
    D_o >= d_safe as one row per link-obstacle pair (the exact minimum is >= d_safe exactly when
    every pair is; docs/nmpc.md); (Np, 8 + P) in rad/s and m. A disabled clearance constraint
    reads -1 (never active); an empty obstacle slot about -FAR."""
    qd = pred.states[:, 4:]
    vel = jnp.concatenate([qd - config.qd_max[None, :], config.qd_min[None, :] - qd], axis=1)
    clr = jnp.where(config.clearance_constraint > 0, config.d_safe - pred.pairs, -1.0)
    c = jnp.concatenate([vel, clr], axis=1)
    # past N_p: -1, never active, no slope
    return jnp.where(step_mask(config)[:, None], c, -1.0)


def constraint_scale(config: NMPCConfig, pairs: int) -> jax.Array:
    """(8 + pairs,) the natural unit of each column of `constraints`: half the velocity range
    of the joint [rad/s], and do_max [m] for each clearance pair. Violations are compared in
    these units."""
    half = velocity_scale(config)
    return jnp.concatenate([half, half, jnp.broadcast_to(config.do_max, (pairs,))])


def cost(config: NMPCConfig, params: ArmParams, U, x0, desired, obstacles) -> jax.Array:
    """Eq. (5) (plus the self-motion, move-suppression and terminal terms), scalar.

    Args:
      config: controller settings.
      params: the model's arm parameters.
      U: (Nc, 4) voltage moves [V].
      x0: (8,) current state.
      desired: (Np, 3) desired end-effector positions at k+1..k+Np [m].
      obstacles: Obstacles whose sphere centres are (Np, S, 3), predicted over the horizon;
        radii (S,), or (Np, S) per horizon step.
    """
    return prediction_cost(config, predict(config, params, U, x0, desired, obstacles), U)
