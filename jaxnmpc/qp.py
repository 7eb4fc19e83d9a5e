"""A small dense QP with box bounds and elastic (l1-penalised) linear inequalities, solved by a
primal-dual interior-point method in at most a fixed number of iterations.

    minimise    1/2 x^T H x + g^T x + nu^T t
    subject to  G x - t <= h,   t >= 0,   lo <= x <= hi

For a feasible problem and multipliers below nu this is the QP with the hard constraints G x <= h
(t = 0); when they cannot all hold (a joint already faster than its bound) it minimises their
weighted violation instead of failing, as the elastic mode of SQP codes does. The elastic slacks
t are eliminated from every Newton system, so each iteration factors one n x n matrix.

Written for one problem (vmap outside). The loop has a static count, and may stop once the
iterate is held (`stop_when_held`: the same solution, in a while loop that reverse mode cannot
pass).
Mehrotra's predictor-corrector: two solves with one Cholesky factor per iteration. Design and
measurements: docs/nmpc.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc._pytree import all_finite
from jaxnmpc.geometry import safe_norm

__all__ = ["HOLD_GAP", "hold_gap", "QPSolution", "row_norms", "solve", "STEP_TO_BOUNDARY"]

STEP_TO_BOUNDARY = 0.99  # fraction of the step to the nearest bound that an iteration takes
# duality measure of the normalised problem at which a float64 iterate is held: float64's
# resolution (eps 2.2e-16), below which a step changes nothing that matters and its
# reverse-mode derivative, compiled, can be NaN (docs/sensitivity.md); other precisions hold at
# the same number of their ulps (`hold_gap`)
HOLD_GAP = 1e-15
_TINY = 1e-30


class QPSolution(NamedTuple):
    x: jax.Array  # (n,) minimiser
    z: jax.Array  # (m,) multipliers of G x - t <= h (0 <= z <= nu)
    t: jax.Array  # (m,) elastic slacks: violation of G x <= h at x
    gap: jax.Array  # () final mean complementarity (the duality measure)


class _Iterate(NamedTuple):
    x: jax.Array  # (n,) primal
    t: jax.Array  # (m,) elastic slacks
    s: jax.Array  # (m,) slacks of G x - t <= h
    a: jax.Array  # (n,) slacks of x <= hi
    b: jax.Array  # (n,) slacks of x >= lo
    z: jax.Array  # (m,) multipliers of G x - t <= h
    w: jax.Array  # (m,) multipliers of t >= 0
    p: jax.Array  # (n,) multipliers of x <= hi
    q: jax.Array  # (n,) multipliers of x >= lo


class _Loop(NamedTuple):
    """The carry of the early-stopping loop."""

    i: jax.Array  # () iterations taken
    v: _Iterate


class _Problem(NamedTuple):
    H: jax.Array  # (n, n)
    g: jax.Array  # (n,)
    G: jax.Array  # (m, n)
    h: jax.Array  # (m,)
    lo: jax.Array  # (n,)
    hi: jax.Array  # (n,)
    nu: jax.Array  # (m,)


def _residuals(P: _Problem, v: _Iterate):
    """Dual and primal residuals (r_x, r_t, r_s, r_a, r_b)."""
    r_x = P.H @ v.x + P.g + P.G.T @ v.z + v.p - v.q
    r_t = P.nu - v.z - v.w
    r_s = P.G @ v.x - v.t + v.s - P.h
    r_a = v.x + v.a - P.hi
    r_b = -v.x + v.b + P.lo
    return r_x, r_t, r_s, r_a, r_b


def _direction(P: _Problem, v: _Iterate, chol, res, comp) -> _Iterate:
    """The Newton direction for complementarity targets comp = (c_sz, c_tw, c_ap, c_bq), with
    t, s and the box slacks eliminated: (H + G^T E G + D_box) dx = rhs."""
    r_x, r_t, r_s, r_a, r_b = res
    c_sz, c_tw, c_ap, c_bq = comp
    dz_s, dw_t = v.z / v.s, v.w / v.t
    rho_t = r_t + c_sz / v.s - dz_s * r_s + c_tw / v.t
    rhs = (-r_x - P.G.T @ (-c_sz / v.s + dz_s * r_s + dz_s * rho_t / (dz_s + dw_t))
           + c_ap / v.a - v.p / v.a * r_a - c_bq / v.b + v.q / v.b * r_b)
    dx = jax.scipy.linalg.cho_solve(chol, rhs)
    Gdx = P.G @ dx
    dt = (dz_s * Gdx - rho_t) / (dz_s + dw_t)
    ds = -r_s - Gdx + dt
    da = -r_a - dx
    db = -r_b + dx
    return _Iterate(
        x=dx, t=dt, s=ds, a=da, b=db,
        z=(-c_sz - v.z * ds) / v.s, w=(-c_tw - v.w * dt) / v.t,
        p=(-c_ap - v.p * da) / v.a, q=(-c_bq - v.q * db) / v.b)


def _max_step(v: _Iterate, d: _Iterate):
    """The largest step in [0, 1] keeping every slack and multiplier positive."""
    ratios = [jnp.min(jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), 1.0))
              for x, dx in zip(v[1:], d[1:], strict=True)]  # every field but x
    return jnp.minimum(1.0, jnp.min(jnp.stack(ratios)))


def _pairs(v: _Iterate):
    return v.s * v.z, v.t * v.w, v.a * v.p, v.b * v.q


class _Keep(NamedTuple):
    """Which components take part (a padded problem's others are frozen at their start and
    leave no trace in the measure or the step length); None: all."""

    x: jax.Array | None  # (n,) bool, the variables (and their box slacks and multipliers)
    m: jax.Array | None  # (m,) bool, the rows of G x - t <= h (and t, s, z, w)


def _freeze(d: _Iterate, keep: _Keep) -> _Iterate:
    """The direction with the frozen components' entries 0."""
    if keep.x is None:
        return d
    kx = lambda a: jnp.where(keep.x, a, 0.0)  # noqa: E731
    km = lambda a: jnp.where(keep.m, a, 0.0)  # noqa: E731
    return _Iterate(x=kx(d.x), t=km(d.t), s=km(d.s), a=kx(d.a), b=kx(d.b), z=km(d.z),
                    w=km(d.w), p=kx(d.p), q=kx(d.q))


def _mean_gap(v: _Iterate, keep: _Keep):
    if keep.x is None:
        return sum(jnp.sum(c) for c in _pairs(v)) / (2 * (v.s.size + v.a.size))
    sz, tw, ap, bq = _pairs(v)
    total = (jnp.sum(jnp.where(keep.m, sz + tw, 0.0)) + jnp.sum(jnp.where(keep.x, ap + bq, 0.0)))
    return total / (2 * (jnp.sum(keep.m) + jnp.sum(keep.x))).astype(total.dtype)


def hold_gap(dtype) -> float:
    """HOLD_GAP in float64, the same number of ulps in another precision (float32: 5.4e-7)."""
    return HOLD_GAP * float(jnp.finfo(dtype).eps / jnp.finfo(jnp.float64).eps)


def _ip_step(P: _Problem, keep: _Keep, start: _Iterate, held: _Iterate,
             guard: bool = True) -> _Iterate:
    """One Mehrotra predictor-corrector iteration; the iterate is held once its duality measure
    is at `hold_gap`. `guard` False (static): the caller's loop has stopped at the hold, so the
    iterate is live, and the test and its stand-in are left out."""
    live = _live(held, keep) if guard else True
    # a held iterate steps from a stand-in (the start), and the step is discarded: a reverse
    # pass multiplies the discarded step's partials by a zero cotangent, so they must be finite
    v = jax.tree.map(lambda a, b: jnp.where(live, a, b), held, start) if guard else held
    res = _residuals(P, v)
    E = (v.z / v.s) * (v.w / v.t) / (v.z / v.s + v.w / v.t)
    K = P.H + P.G.T @ (E[:, None] * P.G) + jnp.diag(v.p / v.a + v.q / v.b)
    chol = jax.scipy.linalg.cho_factor(K, lower=True)
    pairs = _pairs(v)
    mu = _mean_gap(v, keep)
    affine = _freeze(_direction(P, v, chol, res, pairs), keep)
    alpha = _max_step(v, affine)
    trial = jax.tree.map(lambda x, d: x + alpha * d, v, affine)
    sigma = (_mean_gap(trial, keep) / jnp.maximum(mu, _TINY)) ** 3
    cross = (affine.s * affine.z, affine.t * affine.w, affine.a * affine.p, affine.b * affine.q)
    comp = tuple(c + dc - sigma * mu for c, dc in zip(pairs, cross, strict=True))
    d = _freeze(_direction(P, v, chol, res, comp), keep)
    alpha = STEP_TO_BOUNDARY * _max_step(v, d)
    new = jax.tree.map(lambda x, dx: x + alpha * dx, v, d)
    ok = live & all_finite(new)
    return jax.tree.map(lambda x, y: jnp.where(ok, y, x), held, new)


def _start(P: _Problem) -> _Iterate:
    """A strictly feasible start: the box's centre, elastic slacks making every row hold by 1."""
    x = 0.5 * (P.lo + P.hi)
    t = jnp.maximum(P.G @ x - P.h, 0.0) + 1.0
    ones_n = jnp.ones_like(P.lo)
    return _Iterate(x=x, t=t, s=P.h - P.G @ x + t, a=P.hi - x, b=x - P.lo,
                    z=0.5 * P.nu, w=0.5 * P.nu, p=ones_n, q=ones_n)


def row_norms(G) -> jax.Array:
    """(m,) the lengths of G's (m, n) rows, 1 for a zero row (a disabled constraint reads as a
    constant). By `safe_norm`: sqrt's derivative at 0 is infinite, and a zero cotangent times
    it is NaN in reverse mode."""
    norm = safe_norm(G, axis=1)
    return jnp.where(norm > 0, norm, 1.0)


def _live(v: _Iterate, keep: _Keep) -> jax.Array:
    """Whether an iterate still steps: its duality measure above `hold_gap`."""
    return _mean_gap(v, keep) > hold_gap(v.x.dtype)


def solve(H, g, G, h, lo, hi, nu, iterations: int, keep_x=None, keep_m=None,
          stop_when_held: bool = False) -> QPSolution:
    """Solve the elastic box QP above.

    Args:
      H: (n, n) symmetric positive definite.
      g: (n,).
      G, h: (m, n), (m,): the inequalities G x <= h, penalised by nu (m,) > 0 per unit of
        violation when they cannot hold.
      lo, hi: (n,) bounds, lo < hi.
      iterations: interior-point iterations (static).
      keep_x, keep_m: (n,), (m,) bool, or None (all): the variables and rows that take part.
        A padded problem's other variables must not couple to them (zero off-diagonal H, zero
        columns of G) and its other rows must be zero in G; they are then frozen, and the
        iterates of the rest are those of the problem without them (to rounding). Their x, z
        and t are returned as 0.
      stop_when_held: stop at the first held iterate (static). A held iterate never changes
        again (`_ip_step`), so the solution is the fixed count's; but the loop is then a while
        loop, which reverse mode cannot differentiate. Under vmap it runs to the batch's last
        held instance.

    Returns:
      QPSolution, its multipliers z for the problem as given (rows and objective are
      normalised inside).
    """
    # rows of G to unit length and the objective to unit size: the interior-point measure then
    # weighs every constraint alike whatever its units (rad/s, m)
    norm = row_norms(G)
    scale = 1.0 / jnp.maximum(jnp.maximum(jnp.max(jnp.abs(jnp.diag(H))), jnp.max(jnp.abs(g))),
                              jnp.finfo(g.dtype).tiny)
    P = _Problem(H=scale * H, g=scale * g, G=G / norm[:, None], h=h / norm, lo=lo, hi=hi,
                 nu=scale * nu * norm)
    keep = _Keep(keep_x, keep_m)
    start = _start(P)
    if stop_when_held:
        v = jax.lax.while_loop(lambda c: (c.i < iterations) & _live(c.v, keep),
                               lambda c: _Loop(c.i + 1, _ip_step(P, keep, start, c.v, False)),
                               _Loop(jnp.zeros((), jnp.int32), start)).v
    else:
        v = jax.lax.fori_loop(0, iterations, lambda _, v: _ip_step(P, keep, start, v), start)
    x, z, t = v.x, v.z / (scale * norm), v.t * norm
    if keep_x is not None:
        x, z, t = jnp.where(keep_x, x, 0.0), jnp.where(keep_m, z, 0.0), jnp.where(keep_m, t, 0.0)
    return QPSolution(x=x, z=z, t=t, gap=_mean_gap(v, keep))
