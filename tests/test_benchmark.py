"""The CasADi + IPOPT reference against the JAX model, and a smoke run of `jaxnmpc bench`."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_nmpc import instance

from jaxnmpc import casadi_reference as cr
from jaxnmpc import cli, dynamics, nmpc
from jaxnmpc.params import ArmParams

P = ArmParams.paper()


def test_lagrangian_dynamics_match_the_closed_form():
    """CasADi derives M, C and G from the rods' kinetic energy by AD: a second derivation."""
    f = cr.state_derivative(P)
    r = np.random.default_rng(0)
    for _ in range(5):
        x, V = r.normal(size=8) * np.r_[np.ones(4), 0.5 * np.ones(4)], r.normal(size=4) * 10
        a = np.asarray(f(x, V)).ravel()
        b = np.asarray(dynamics.state_derivative(P, jnp.asarray(x), jnp.asarray(V)))
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)


@pytest.fixture(scope="module")
def ipopt():
    config = nmpc.NMPCConfig.soft_only(clearance_constraint=1.0)
    return config, cr.IpoptSolver(config, P, 1, 1)


def problem(seed):
    x0, d, o = instance(seed)
    return cr.Problem(*(np.asarray(v) for v in (x0, d, o.spheres.center, o.spheres.radius,
                                                 o.boxes.center, o.boxes.half_extents,
                                                 o.boxes.rotation))), (x0, d, o)


def test_casadi_cost_equals_jax_cost(ipopt):
    config, solver = ipopt
    r = np.random.default_rng(1)
    cost = jax.jit(nmpc.cost)
    for seed in range(3):
        pr, (x0, d, o) = problem(seed)
        U = r.uniform(-24, 24, (2, 4))
        np.testing.assert_allclose(solver.objective(pr, U),
                                   float(cost(config, P, jnp.asarray(U), x0, d, o)), rtol=1e-10)


def test_ipopt_solves_to_a_feasible_point_no_worse_than_its_start(ipopt):
    config, solver = ipopt
    pr, (x0, d, o) = problem(2)
    U, stats = solver.solve(pr, np.zeros((2, 4)))
    assert stats["success"], stats
    pred = nmpc.predict(config, P, jnp.asarray(U), x0, d, o)
    assert float(jnp.max(nmpc.constraints(config, pred))) <= 1e-6
    assert np.all(np.abs(U) <= 24 + 1e-8)
    assert solver.objective(pr, U) <= solver.objective(pr, np.zeros((2, 4)))


def test_bench_quick_smoke(tmp_path):
    code = cli.main(["bench", "--quick", "--problems", "3", "--batches", "1", "--sections",
                     "compare,predictor", "--out", str(tmp_path)])
    assert code == 0
    s = json.loads((tmp_path / "results" / "solvers.json").read_text())["summary"]
    assert set(s) >= {"jaxnmpc", "slsqp_exact", "slsqp_fd", "ipopt", "speedup"}
    for k in ("jaxnmpc", "slsqp_exact", "slsqp_fd", "ipopt"):
        assert np.isfinite(s[k]["median_s"]) and s[k]["median_s"] > 0
    assert s["jaxnmpc"]["max_violation"] <= 1e-3
    report = (tmp_path / "REPORT.md").read_text()
    assert "CasADi + IPOPT" in report and "Predictor update" in report
    assert (tmp_path / "results" / "solvers.png").stat().st_size > 0
