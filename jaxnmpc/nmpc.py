"""The NMPC of the paper's Secs. 3 and 5: cost (5), constraints (7)-(8), solved by projected
gradient inside an augmented Lagrangian, over the N_c voltage moves.

Everything is one pure function of arrays: `solve` jits, vmaps across scenarios and
differentiates (through its unrolled, fixed-count iterations). Design and measured choices:
docs/nmpc.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import dynamics
from jaxnmpc._pytree import pytree_dataclass
from jaxnmpc._validate import as_array, check, check_int, concrete
from jaxnmpc.geometry import Obstacles, soft_clearance
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams

_STATIC = ("Np", "Nc", "outer_iterations", "inner_iterations", "substeps")
DIFFERENTIATION = ("implicit", "unrolled")
_SCALARS = ("T", "Q", "R", "dp_min", "dp_max", "do_min", "do_max", "d_safe", "clearance_constraint",
            "move_weight", "terminal_weight", "clearance_temperature", "dp_smoothing", "rho",
            "rho_growth", "rho_max", "tol")


@pytree_dataclass(static=_STATIC + ("differentiation",))
class NMPCConfig:
    """Controller settings. Shapes and iteration counts are static (a change recompiles); every
    number a user may sweep or differentiate is a traced leaf (a change does not).

    Attributes:
      Np, Nc: prediction and control horizons (N_c <= N_p); moves beyond N_c repeat the last.
      outer_iterations: augmented-Lagrangian multiplier updates.
      inner_iterations: projected-gradient steps per multiplier update.
      substeps: RK4 substeps of the prediction model per sampling period.
      differentiation: how derivatives pass through `solve`: "implicit" (the implicit-function
        theorem at the returned solution; cheap to compile and to store) or "unrolled" (through
        every iteration). docs/nmpc.md.
      T: sampling period [s].
      Q, R: weights of the tracking and obstacle terms of eq. (5).
      dp_min, dp_max, do_min, do_max: normalisation ranges of eq. (5) [m].
      v_min, v_max: (4,) voltage bounds of eq. (7) [V].
      qd_min, qd_max: (4,) joint-velocity bounds of eq. (8) [rad/s], on every predicted state.
      d_safe: [m] clearance bound of the optional hard constraint D_o >= d_safe.
      clearance_constraint: 1.0 turns that constraint on, 0.0 off (traced, so it sweeps).
      move_weight: weight of sum |V(k+j) - V(k+j-1)|^2 / 24^2 (move suppression; paper: 0).
      terminal_weight: extra weight on the last step's tracking term (paper: 0).
      clearance_temperature: soft-min temperature of D_o [m] (docs/geometry.md).
      dp_smoothing: eps [m] of D_p = sqrt(|e|^2 + eps^2) - eps, differentiable at e = 0.
      rho, rho_growth, rho_max: initial penalty, its growth factor, its cap.
      tol: tolerance on the projected-gradient step and on constraint violation.
    """

    Np: int = 5
    Nc: int = 2
    outer_iterations: int = 4
    inner_iterations: int = 15
    substeps: int = 1
    differentiation: str = "implicit"
    T: jax.Array = 0.5
    Q: jax.Array = 1.0
    R: jax.Array = 0.1
    dp_min: jax.Array = 0.0
    dp_max: jax.Array = 2.4
    do_min: jax.Array = 0.0
    do_max: jax.Array = 1.2
    v_min: jax.Array = (-24.0,) * 4
    v_max: jax.Array = (24.0,) * 4
    qd_min: jax.Array = (-np.deg2rad(400.0),) * 4
    qd_max: jax.Array = (np.deg2rad(400.0),) * 4
    d_safe: jax.Array = 0.02
    clearance_constraint: jax.Array = 0.0
    move_weight: jax.Array = 0.0
    terminal_weight: jax.Array = 0.0
    clearance_temperature: jax.Array = 0.005
    dp_smoothing: jax.Array = 1e-3
    rho: jax.Array = 10.0
    rho_growth: jax.Array = 5.0
    rho_max: jax.Array = 1e5
    tol: jax.Array = 1e-6

    def __post_init__(self):
        for name in _STATIC:
            check_int(f"NMPCConfig.{name}", getattr(self, name), 1)
        if self.differentiation not in DIFFERENTIATION:
            raise ValueError(f"NMPCConfig.differentiation: expected one of {DIFFERENTIATION}, "
                             f"got {self.differentiation!r}")
        if self.Nc > self.Np:
            raise ValueError(f"NMPCConfig.Nc: must be <= Np = {self.Np}, got {self.Nc}")
        for name in _SCALARS + ("v_min", "v_max", "qd_min", "qd_max"):
            object.__setattr__(self, name, as_array(getattr(self, name)))
        for name in _SCALARS:
            check(f"NMPCConfig.{name}", getattr(self, name), shape=(),
                  positive=name in ("T", "clearance_temperature", "rho", "rho_max"),
                  nonnegative=name in ("Q", "R", "move_weight", "terminal_weight", "dp_smoothing",
                                       "dp_min", "do_min", "clearance_constraint", "tol"))
        for name in ("v_min", "v_max", "qd_min", "qd_max"):
            check(f"NMPCConfig.{name}", getattr(self, name), shape=(4,))
        for lo, hi in (("v_min", "v_max"), ("qd_min", "qd_max"), ("dp_min", "dp_max"),
                       ("do_min", "do_max")):
            a, b = (concrete(getattr(self, n)) for n in (lo, hi))
            if a is not None and b is not None and not np.all(a < b):
                raise ValueError(f"NMPCConfig.{lo}: must be < {hi}, got {a.tolist()} >= "
                                 f"{b.tolist()}")

    @classmethod
    def paper(cls, **overrides) -> NMPCConfig:
        """T = 0.5 s, N_p = 5, N_c = 2, |V| <= 24 V, |qd| <= 400 deg/s, eq. (5) ranges; the weights
        Q = 1, R = 0.1 are this project's choice (the paper gives none; docs/nmpc.md)."""
        return cls(**overrides)

    def astype(self, dtype) -> NMPCConfig:
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


class SolveResult(NamedTuple):
    U: jax.Array  # (Nc, 4) optimal voltage moves [V]
    cost: jax.Array  # () cost (5) (plus the optional terms) at U
    violation: jax.Array  # () max constraint violation at U (rad/s or m)
    multipliers: jax.Array  # (Np, 9) velocity (8) and clearance (1) multipliers
    pg_norm: jax.Array  # () norm of the last scaled projected-gradient step
    iterations: jax.Array  # () int32 inner iterations that changed U
    converged: jax.Array  # () bool: pg_norm <= max(tol, 1e-4) and violation <= 1e-3
    fallback: jax.Array  # () bool: non-finite input or result, U is the shifted warm start
    penalty: jax.Array  # () final augmented-Lagrangian penalty rho


class Prediction(NamedTuple):
    states: jax.Array  # (Np, 8) predicted (q, qd)
    tip: jax.Array  # (Np, 3) predicted end-effector
    dp: jax.Array  # (Np,) D_p
    do: jax.Array  # (Np,) smooth D_o


def moves(config: NMPCConfig, U: jax.Array) -> jax.Array:
    """The N_p applied voltages: (Nc, 4) -> (Np, 4), the last move held (eq. 4)."""
    idx = np.minimum(np.arange(config.Np), config.Nc - 1)
    return U[idx]


def obstacles_at(obstacles: Obstacles, j) -> Obstacles:
    """The obstacles at horizon step j from a set whose sphere centres are (Np, S, 3)."""
    return obstacles.replace(spheres=obstacles.spheres.replace(
        center=obstacles.spheres.center[j]))


def predict(config: NMPCConfig, params: ArmParams, U, x0, desired, obstacles) -> Prediction:
    """Roll the model over the horizon and evaluate the distances of eq. (5)."""
    states = dynamics.rollout(params, x0, moves(config, U), config.T, config.substeps)
    tip = jax.vmap(forward_kinematics, (None, 0))(params, states[:, :4])
    e = tip - desired
    eps = config.dp_smoothing
    dp = jnp.sqrt(jnp.sum(e * e, axis=1) + eps**2) - eps
    do = jax.vmap(lambda q, j: soft_clearance(params, q, obstacles_at(obstacles, j),
                                              config.clearance_temperature))(
        states[:, :4], jnp.arange(config.Np))
    return Prediction(states, tip, dp, do)


def _cost_terms(config: NMPCConfig, pred: Prediction, U) -> jax.Array:
    track = (jnp.exp(pred.dp) - jnp.exp(config.dp_min)) / (
        jnp.exp(config.dp_max) - jnp.exp(config.dp_min))
    avoid = (jnp.exp(-pred.do) - jnp.exp(-config.do_max)) / (
        jnp.exp(-config.do_min) - jnp.exp(-config.do_max))
    J = jnp.sum(config.Q * track + config.R * avoid) + config.terminal_weight * track[-1]
    dU = jnp.diff(U, axis=0) / 24.0
    return J + config.move_weight * jnp.sum(dU * dU)


def constraints(config: NMPCConfig, pred: Prediction) -> jax.Array:
    """c(U) <= 0: velocity bounds (8) on every predicted state and the optional clearance bound;
    (Np, 9) in rad/s and m. A disabled clearance constraint reads -1 (never active)."""
    qd = pred.states[:, 4:]
    vel = jnp.concatenate([qd - config.qd_max[None, :], config.qd_min[None, :] - qd], axis=1)
    clr = jnp.where(config.clearance_constraint > 0, config.d_safe - pred.do, -1.0)
    return jnp.concatenate([vel, clr[:, None]], axis=1)


def cost(config: NMPCConfig, params: ArmParams, U, x0, desired, obstacles) -> jax.Array:
    """Eq. (5) (plus the optional move-suppression and terminal terms), scalar.

    Args:
      config: controller settings. params: the model's arm parameters.
      U: (Nc, 4) voltage moves [V]. x0: (8,) current state.
      desired: (Np, 3) desired end-effector positions at k+1..k+Np [m].
      obstacles: Obstacles whose sphere centres are (Np, S, 3), predicted over the horizon.
    """
    return _cost_terms(config, predict(config, params, U, x0, desired, obstacles), U)


def _lagrangian(config: NMPCConfig, params: ArmParams, U, args, lam, rho) -> jax.Array:
    """The PHR augmented Lagrangian of the inequality-constrained problem, scalar."""
    pred = predict(config, params, U, *args)
    c = constraints(config, pred)
    return _cost_terms(config, pred, U) + jnp.sum(
        jnp.maximum(0.0, lam + rho * c) ** 2 - lam**2) / (2 * rho)


def _box(config: NMPCConfig, dtype):
    lo = jnp.broadcast_to(config.v_min, (config.Nc, 4)).astype(dtype)
    hi = jnp.broadcast_to(config.v_max, (config.Nc, 4)).astype(dtype)
    return lo, hi


@jax.custom_jvp
def _at_solution(U, data):
    """The identity on a solution U; its derivative is that of the implicit-function theorem.

    At the returned U the gradient of the last augmented Lagrangian vanishes on the voltages
    strictly inside the box (7), and those at a bound stay there. So dU = -H_ff^-1 d(grad_f L)
    on the free voltages and 0 on the bound ones, with H the Lagrangian's Hessian in U and the
    multipliers and penalty held at their final values (docs/nmpc.md).
    """
    return U


@_at_solution.defjvp
def _at_solution_jvp(primals, tangents):
    U, data = primals
    _, ddata = tangents
    config, params, args, lam, rho = data

    def grad_u(data):
        return jax.grad(_lagrangian, argnums=2)(data[0], data[1], U, *data[2:])

    _, dg = jax.jvp(grad_u, (data,), (ddata,))
    n = U.size
    H = jax.hessian(_lagrangian, argnums=2)(config, params, U, args, lam, rho).reshape(n, n)
    lo, hi = _box(config, U.dtype)
    u = U.reshape(-1)
    free = (u > lo.reshape(-1)) & (u < hi.reshape(-1))
    both = free[:, None] & free[None, :]
    Hf = jnp.where(both, 0.5 * (H + H.T), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    dU = -jnp.linalg.solve(Hf, jnp.where(free, dg.reshape(-1), 0.0))
    return U, dU.reshape(U.shape)


class _Inner(NamedTuple):
    U: jax.Array
    value: jax.Array
    grad: jax.Array
    alpha: jax.Array
    step_norm: jax.Array
    moved: jax.Array


def solve(config: NMPCConfig, params: ArmParams, x0, desired, obstacles,
          warm: SolveResult | None = None) -> SolveResult:
    """Minimise the cost over U subject to (7) by projection and (8) (+ clearance) by an
    augmented Lagrangian, in a fixed number of iterations.

    Args:
      config, params, x0, desired, obstacles: as for `cost`.
      warm: the previous sample's result; its U and multipliers are shifted by one move.

    Returns:
      SolveResult. Non-finite inputs or results return the (shifted) warm start with
      `fallback` set, never NaN. With `config.differentiation == "implicit"` derivatives reach
      U and cost by the implicit-function theorem, not the multipliers or the counters.
    """
    dtype = jnp.result_type(x0)
    if warm is None:
        warm = initial_guess(config, dtype)
    implicit = config.differentiation == "implicit"
    # implicit: the iterations see constants, so autodiff traces nothing through them
    loop_config, loop_params, x0l, desired_l, obstacles_l, warm = (
        jax.lax.stop_gradient((config, params, x0, desired, obstacles, warm)) if implicit
        else (config, params, x0, desired, obstacles, warm))
    lo, hi = _box(loop_config, dtype)
    U0 = jnp.clip(jnp.concatenate([warm.U[1:], warm.U[-1:]], axis=0), lo, hi)
    lam0 = jnp.concatenate([warm.multipliers[1:], warm.multipliers[-1:]], axis=0)
    U0 = jnp.where(jnp.all(jnp.isfinite(U0)), U0, 0.0)
    lam0 = jnp.where(jnp.all(jnp.isfinite(lam0)), lam0, 0.0)

    def finite_or_zero(x, ok):
        return jnp.where(ok, x, 0.0)

    inputs_ok = (jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(desired))
                 & jnp.all(jnp.isfinite(obstacles.spheres.center)))

    def safe(x0, desired, obstacles):
        # Iterate on safe stand-ins so no NaN is ever produced, then fall back.
        return (finite_or_zero(x0, inputs_ok), finite_or_zero(desired, inputs_ok),
                obstacles.replace(spheres=obstacles.spheres.replace(
                    center=finite_or_zero(obstacles.spheres.center, inputs_ok))))

    loop_args = safe(x0l, desired_l, obstacles_l)

    def objective(U, lam, rho):
        return _lagrangian(loop_config, loop_params, U, loop_args, lam, rho)

    value_and_grad = jax.value_and_grad(objective)
    n = config.Nc * 4
    eye = jnp.eye(n, dtype=dtype)

    def metric(U, lam, rho):
        """The augmented Lagrangian's Hessian, made positive definite: (n, n).

        The step is then a projected Newton step (Bertsekas): the voltages of joints 1-2 move the
        tip ~10x less than those of joints 3-4, and the tracking term is stiff near zero error,
        so unscaled gradient steps crawl. Eigenvalues are floored at 1e-6 of the largest.
        """
        H = jax.hessian(objective)(U, lam, rho).reshape(n, n)
        w, v = jnp.linalg.eigh(0.5 * (H + H.T))
        w = jnp.maximum(jnp.abs(w), 1e-6 * jnp.max(jnp.abs(w)) + 1e-12)
        return (v * w[None, :]) @ v.T

    def direction(H, U, grad):
        """Newton direction on the free voltages; a diagonal step on those held at a bound by a
        gradient pointing outward (the binding set of projected Newton), then clipped."""
        g = grad.reshape(-1)
        u = U.reshape(-1)
        binding = ((u <= lo.reshape(-1)) & (g > 0)) | ((u >= hi.reshape(-1)) & (g < 0))
        free = ~binding
        Hf = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(
            jnp.where(binding, jnp.diag(H), 0.0))
        return -jnp.linalg.solve(Hf + 1e-12 * eye, g).reshape(U.shape)

    def inner(carry: _Inner, lam, rho, H):
        U, value, grad, alpha = carry.U, carry.value, carry.grad, carry.alpha
        trial = jnp.clip(U + alpha * direction(H, U, grad), lo, hi)
        s = trial - U
        new_value, new_grad = value_and_grad(trial, lam, rho)
        # Armijo test on the projection arc: accept only a sufficient decrease
        ok = jnp.isfinite(new_value) & (new_value <= value + 1e-4 * jnp.sum(grad * s))
        step_norm = jnp.sqrt(jnp.sum(s * s))
        done = step_norm <= loop_config.tol
        accept = ok & ~done
        # full steps after a success, halving after a failure
        grown = jnp.minimum(2.0 * alpha, 1.0)
        alpha = jnp.where(accept, grown, jnp.where(done, alpha, 0.5 * alpha))
        return _Inner(
            U=jnp.where(accept, trial, U), value=jnp.where(accept, new_value, value),
            grad=jnp.where(accept, new_grad, grad), alpha=alpha,
            step_norm=jnp.where(accept | done, step_norm, carry.step_norm),
            moved=carry.moved + accept.astype(jnp.int32))

    def outer(carry, _):
        U, lam, rho, moved, prev_violation, _ = carry
        value, grad = value_and_grad(U, lam, rho)
        H = metric(U, lam, rho)
        state = _Inner(U, value, grad, jnp.ones((), dtype), jnp.asarray(jnp.inf, dtype), moved)
        state = jax.lax.fori_loop(0, config.inner_iterations,
                                  lambda i, s: inner(s, lam, rho, H), state)
        c = constraints(loop_config, predict(loop_config, loop_params, state.U, *loop_args))
        violation = jnp.max(jnp.maximum(c, 0.0))
        new_lam = jnp.maximum(0.0, lam + rho * c)
        new_rho = jnp.where(violation > 0.25 * prev_violation,
                            jnp.minimum(rho * loop_config.rho_growth, loop_config.rho_max), rho)
        carry = (state.U, new_lam, new_rho, state.moved, violation, state.step_norm)
        return carry, (lam, rho)  # the multipliers and penalty this U minimised for

    inf = jnp.asarray(jnp.inf, dtype)
    init = (U0, lam0, jnp.asarray(loop_config.rho, dtype), jnp.zeros((), jnp.int32), inf, inf)
    (U, lam, rho, moved, _, step_norm), (lam_used, rho_used) = jax.lax.scan(
        outer, init, None, length=config.outer_iterations)

    args = safe(x0, desired, obstacles)
    if implicit:
        U = _at_solution(U, (config, params, args, lam_used[-1], rho_used[-1]))
    pred = predict(config, params, U, *args)
    J = _cost_terms(config, pred, U)
    violation = jnp.max(jnp.maximum(constraints(config, pred), 0.0))
    finite = jnp.isfinite(J) & jnp.all(jnp.isfinite(U)) & jnp.all(jnp.isfinite(lam))
    ok = inputs_ok & finite
    return SolveResult(
        U=jnp.where(ok, U, U0), cost=jnp.where(ok, J, jnp.inf),
        violation=jnp.where(ok, violation, jnp.inf), multipliers=jnp.where(ok, lam, lam0),
        pg_norm=step_norm, iterations=moved,
        converged=ok & (step_norm <= jnp.maximum(config.tol, 1e-4)) & (violation <= 1e-3),
        fallback=~ok, penalty=rho)


def initial_guess(config: NMPCConfig, dtype=None) -> SolveResult:
    """A zero-voltage 'previous result' to warm-start the first solve."""
    dtype = dtype or jnp.result_type(float)
    z = jnp.zeros((), dtype)
    return SolveResult(
        U=jnp.zeros((config.Nc, 4), dtype), cost=z, violation=z,
        multipliers=jnp.zeros((config.Np, 9), dtype), pg_norm=z,
        iterations=jnp.zeros((), jnp.int32), converged=jnp.zeros((), bool),
        fallback=jnp.zeros((), bool), penalty=jnp.asarray(config.rho, dtype))
