import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so

from jaxnmpc import nmpc
from jaxnmpc.bench.problems import random_problem as instance  # shared with the benchmark
from jaxnmpc.params import ArmParams

P = ArmParams.paper()
TIGHT = dict(qd_min=(-0.05, -0.05, -0.3, -0.3), qd_max=(0.05, 0.05, 0.3, 0.3))


def stack(items):
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


# jitted once: called eagerly, every solve would compile its SQP loop again (~10 s each)
_solve = jax.jit(nmpc.solve)
_predict = jax.jit(nmpc.predict)


def _cons(config, u, x0, desired, obstacles):
    pred = nmpc.predict(config, P, u.reshape(config.Nc, 4), x0, desired, obstacles)
    return -nmpc.constraints(config, pred).reshape(-1)


def _flat_cost(config, u, x0, desired, obstacles):
    return nmpc.cost(config, P, u.reshape(config.Nc, 4), x0, desired, obstacles)


# compiled once for every instance: the problem data are arguments, not captured constants
_f = jax.jit(_flat_cost)
_g = jax.jit(jax.grad(_flat_cost, argnums=1))
_c = jax.jit(_cons)
_cj = jax.jit(jax.jacfwd(_cons, argnums=1))


def slsqp(config, x0, desired, obstacles, starts):
    data = (x0, desired, obstacles)
    best = None
    for u0 in starts:
        r = so.minimize(lambda u: float(_f(config, u, *data)), u0,
                        jac=lambda u: np.asarray(_g(config, u, *data)),
                        method="SLSQP", bounds=[(-24.0, 24.0)] * (4 * config.Nc),
                        constraints=[{"type": "ineq",
                                      "fun": lambda u: np.asarray(_c(config, u, *data)),
                                      "jac": lambda u: np.asarray(_cj(config, u, *data))}],
                        options={"maxiter": 200, "ftol": 1e-12})
        feasible = np.all(np.asarray(_c(config, r.x, *data)) >= -1e-6)
        if feasible and (best is None or r.fun < best.fun):
            best = r
    return best


N_TEST = 8  # instances per batch: one compiled batched solve serves every test


@pytest.fixture(scope="module")
def batched_solve():
    return jax.jit(jax.vmap(nmpc.solve, in_axes=(None, None, 0, 0, 0)))


@pytest.fixture(scope="module")
def single_solve():
    return _solve


def batch(problems):
    return [stack([p[i] for p in problems]) for i in range(3)]


def against_slsqp(batched_solve, config, problems):
    """Cold-started solves against multi-start SLSQP on the same cost and constraints: per
    instance the relative gap to the best SLSQP, the gain of SLSQP started from our solution,
    the max violation, the fallback flag and whether a velocity bound is active."""
    res = batched_solve(config, P, *batch(problems))
    rows = []
    for i, (x0, d, o) in enumerate(problems):
        ours = np.asarray(res.U[i]).ravel()
        polish = slsqp(config, x0, d, o, [ours])
        best = slsqp(config, x0, d, o, [np.zeros(8), np.full(8, 12.0), np.full(8, -12.0), ours])
        qd = np.abs(np.asarray(_predict(config, P, res.U[i], x0, d, o).states[:, 4:]))
        rows.append(dict(gap=float(res.cost[i]) / best.fun - 1,
                         local_gain=float(res.cost[i]) / polish.fun - 1,
                         violation=float(res.violation[i]), fallback=bool(res.fallback[i]),
                         active=bool(np.any(qd >= 0.999 * np.asarray(config.qd_max)[None, :]))))
    return rows


def test_cold_start_against_slsqp_paper_settings(batched_solve):
    """Cold start at the default budget: optimal, or at a local minimum that SLSQP started
    from our solution cannot improve (docs/nmpc.md has the measured rates)."""
    config = nmpc.NMPCConfig.soft_only()
    rows = against_slsqp(batched_solve, config, [instance(seed) for seed in range(N_TEST)])
    assert all(r["violation"] <= 1e-6 and not r["fallback"] for r in rows), rows
    gaps = np.array([r["gap"] for r in rows])
    assert np.mean(gaps <= 1e-3) >= 0.85, rows
    assert all(r["local_gain"] <= 1e-3 for r in rows), rows


def test_tightened_velocity_bound_held_and_optimal(batched_solve):
    """The velocity bound tightened until it binds: held to 1e-4 rad/s, and optimal."""
    config = nmpc.NMPCConfig.soft_only(**TIGHT)
    rows = against_slsqp(batched_solve, config, [instance(seed, True) for seed in range(N_TEST)])
    assert sum(r["active"] for r in rows) >= N_TEST // 2, rows  # the bound really binds
    assert all(r["violation"] <= 1e-4 and not r["fallback"] for r in rows), rows
    assert all(r["gap"] <= 1e-3 or r["local_gain"] <= 1e-3 for r in rows), rows
    assert np.mean([r["gap"] <= 1e-3 for r in rows]) >= 0.85, rows


def test_vmap_equals_single_and_weights_do_not_recompile(batched_solve, single_solve):
    config = nmpc.NMPCConfig.soft_only()
    problems = [instance(seed) for seed in range(N_TEST)]
    single = single_solve
    res = batched_solve(config, P, *batch(problems))
    for i, p in enumerate(problems[:3]):
        np.testing.assert_allclose(single(config, P, *p).U, res.U[i], atol=1e-9)
    size = single._cache_size()
    single(nmpc.NMPCConfig.soft_only(Q=2.0, R=0.3), P, *problems[0])
    assert single._cache_size() == size


def test_non_finite_input_gives_warm_start_and_flag(single_solve):
    config = nmpc.NMPCConfig.soft_only()
    x0, d, o = instance(0)
    solve = single_solve
    warm = solve(config, P, x0, d, o)
    bad = o.replace(spheres=o.spheres.replace(center=o.spheres.center.at[2, 0, 1].set(jnp.nan)))
    res = solve(config, P, x0, d, bad, warm)
    assert bool(res.fallback)
    np.testing.assert_allclose(res.U, jnp.concatenate([warm.U[1:], warm.U[-1:]]))
    assert bool(jnp.all(jnp.isfinite(res.U))) and bool(jnp.all(jnp.isfinite(res.multipliers)))


def test_initial_speed_beyond_the_bound_is_driven_back(single_solve):
    """Joint 3 starts at 1.5x its speed bound: the solve brakes it, it ends the horizon inside
    the bound, and nothing falls back."""
    config = nmpc.NMPCConfig.soft_only()
    x0, d, o = instance(3)
    bound = float(config.qd_max[2])
    x0 = x0.at[6].set(1.5 * bound)
    res = single_solve(config, P, x0, d, o)
    assert not bool(res.fallback)
    qd = np.abs(np.asarray(_predict(config, P, res.U, x0, d, o).states[:, 6]))
    assert qd[0] < 1.5 * bound and qd[-1] <= bound + 1e-3, qd / bound


W = jnp.asarray(np.random.default_rng(7).normal(size=(2, 4)))


def _optimum(config, Q, x0, d, o):
    """(optimal cost, W . U*): the second tests the solution's own derivative, which the
    optimal cost's hides wherever no constraint is active (envelope theorem)."""
    res = nmpc.solve(config.replace(Q=Q), P, x0, d, o)
    return jnp.stack([res.cost, jnp.sum(W * res.U)])


def _with_value(config, Q, x0, d, o):
    value = _optimum(config, Q, x0, d, o)
    return value, value


# one program for every gradient test of one config structure: the derivative and, as its aux,
# the value that the finite differences call (a second program would compile the solve again)
_jacobian_and_value = jax.jit(jax.jacfwd(_with_value, argnums=(1, 2), has_aux=True))


def _value(config, Q, x0, d, o):
    return _jacobian_and_value(config, Q, x0, d, o)[1]


def gradient_check(config, x0, d, o, rtol, eps=1e-5):
    """Derivatives of the optimum in Q and x0 against central differences of the solve. The
    solve leaves ~1e-8 V (free problems) to ~1e-6 V (active bounds) of noise in U: eps is
    chosen large enough that the differences do not see it."""
    Q = jnp.asarray(1.0)
    (dQ, dx), _ = _jacobian_and_value(config, Q, x0, d, o)
    fd = (_value(config, Q + eps, x0, d, o) - _value(config, Q - eps, x0, d, o)) / (2 * eps)
    np.testing.assert_allclose(dQ, fd, rtol=rtol, atol=1e-7)
    for i in (0, 2, 5):
        e = jnp.zeros(8).at[i].set(eps)
        fd = (_value(config, Q, x0 + e, d, o) - _value(config, Q, x0 - e, d, o)) / (2 * eps)
        np.testing.assert_allclose(dx[:, i], fd, rtol=rtol, atol=1e-7)


# a converged solve: the finite differences then see the solution, not an iteration budget
# (with an active bound the Gauss-Newton steps converge linearly: ~100 iterations to 1e-7 V)
CONVERGED = dict(iterations=200, qp_iterations=20, tol=1e-14)
# With a bound active the reduced Hessian of these problems can have eigenvalues near 1e-5, so
# the solution itself is known to ~1e-4 V: a small move weight conditions the reduced problem,
# so that finite differences can judge the derivative.
ACTIVE = dict(CONVERGED, move_weight=0.1)
# finite differences of a solve known to ~1e-6 V with steps small enough to keep the active
# set: agreement to a few 1e-3 is what they can show (the Q derivatives agree to 2e-4)
ACTIVE_RTOL, ACTIVE_EPS = 5e-3, 1e-3


def test_implicit_gradient_through_solve_matches_finite_differences():
    gradient_check(nmpc.NMPCConfig.soft_only(**CONVERGED), *instance(1), rtol=1e-4)


def test_implicit_gradient_with_active_velocity_bound():
    config = nmpc.NMPCConfig.soft_only(**ACTIVE, **TIGHT)
    x0, d, o = instance(5, True)
    res = _solve(config, P, x0, d, o)
    assert float(jnp.max(res.multipliers[:, :8])) > 1e-3  # a velocity bound is active
    gradient_check(config, x0, d, o, rtol=ACTIVE_RTOL, eps=ACTIVE_EPS)


def test_implicit_gradient_with_active_clearance_bound():
    """The clearance bound set 1 cm above the unconstrained solution's clearance: it binds."""
    x0, d, o = instance(2)
    free = nmpc.NMPCConfig.soft_only(**ACTIVE)
    do = _predict(free, P, _solve(free, P, x0, d, o).U, x0, d, o).do
    # built as `free` was, so that its leaves have the same types: the compiled programs serve
    config = nmpc.NMPCConfig.soft_only(**ACTIVE, clearance_constraint=1.0,
                                       d_safe=float(jnp.min(do)) + 0.01)
    res = _solve(config, P, x0, d, o)
    assert float(jnp.max(res.multipliers[:, 8])) > 1e-3 and float(res.violation) <= 1e-9
    gradient_check(config, x0, d, o, rtol=ACTIVE_RTOL, eps=ACTIVE_EPS)


def test_cost_is_eq5():
    config = nmpc.NMPCConfig.soft_only(dp_smoothing=0.0)
    x0, d, o = instance(1)
    U = jnp.full((2, 4), 3.0)
    pred = _predict(config, P, U, x0, d, o)
    dp = np.linalg.norm(np.asarray(pred.tip - d), axis=1)
    do = np.asarray(pred.do)
    expected = np.sum(1.0 * (np.exp(dp) - 1) / (np.exp(2.4) - 1)
                      + 0.1 * (np.exp(-do) - np.exp(-1.2)) / (1 - np.exp(-1.2)))
    np.testing.assert_allclose(_f(config, U.ravel(), x0, d, o), expected, rtol=1e-12)
    np.testing.assert_allclose(nmpc.moves(config, U), jnp.stack([U[0], U[1], U[1], U[1], U[1]]))


@pytest.mark.parametrize("kwargs,field", [(dict(Nc=6), "Nc"), (dict(Np=0), "Np"),
                                          (dict(T=0.0), "T"), (dict(Q=-1.0), "Q"),
                                          (dict(v_min=(30.0,) * 4), "v_min"),
                                          (dict(R=float("nan")), "R"),
                                          (dict(differentiation="fd"), "differentiation"),
                                          (dict(iterations=0), "iterations"),
                                          (dict(merit_penalty=0.0), "merit_penalty"),
                                          (dict(prediction_margin=-1.0), "prediction_margin"),
                                          (dict(margin_cap=float("nan")), "margin_cap")])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        nmpc.NMPCConfig.soft_only(**kwargs)
