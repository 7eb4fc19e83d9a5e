"""The CasADi model of the benchmark's peers against the JAX model it restates."""

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import compiler, dynamics, geometry, nmpc
from jaxnmpc.bench import casadi_reference
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import random_problem

P = ArmParams.paper()


@pytest.mark.parametrize("kind", list(casadi_reference.DYNAMICS))
def test_casadi_dynamics_match_the_jax_model(kind):
    """"lagrangian": CasADi derives M, C and G from the rods' kinetic energy by AD, a second
    derivation; "closed_form": dynamics.py's terms on CasADi symbols, the peers' model."""
    f = casadi_reference.DYNAMICS[kind](P)
    r = np.random.default_rng(0)
    for _ in range(5):
        x, V = r.normal(size=8) * np.r_[np.ones(4), 0.5 * np.ones(4)], r.normal(size=4) * 10
        a = np.asarray(f(x, V)).ravel()
        b = np.asarray(dynamics.state_derivative(P, jnp.asarray(x), jnp.asarray(V)))
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)


def _rotation(r):
    q, _ = np.linalg.qr(r.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _segments(r, n):
    """Segments around a box: random, degenerate (a point), axis-parallel (breakpoints and
    crossings meet), through the box, touching a face."""
    for i in range(n):
        a = r.normal(size=3) * 0.4
        kind = i % 5
        if kind == 0:
            b = a + r.normal(size=3) * 0.3
        elif kind == 1:
            b = a.copy()
        elif kind == 2:
            b = a.copy()
            b[i % 3] += 0.5
        elif kind == 3:
            b = -a
        else:
            a = np.array([0.1, 0.0, 0.0]) + np.array([0.0, -0.3, 0.0])
            b = a + np.array([0.0, 0.6, 0.0])
        yield a, b


def test_segment_box_distance_equals_geometry():
    a, b, c, h = (ca.SX.sym(n, 3) for n in "abch")
    R = ca.SX.sym("R", 3, 3)
    symbolic = ca.Function("d", [a, b, c, h, R],
                           [casadi_reference.segment_box_distance(a, b, c, h, R)])
    reference = compiler.jit(geometry.segment_box_distance)
    r = np.random.default_rng(0)
    for i, (A, B) in enumerate(_segments(r, 400)):
        rot = np.eye(3) if i % 3 == 0 else _rotation(r)
        C, H = r.normal(size=3) * 0.2 * (i % 5 != 4), r.uniform(0.02, 0.3, 3)
        if i % 5 == 4:
            H = np.array([0.1, 0.2, 0.2])  # the segment touches the face x = 0.1
        want = float(reference(jnp.asarray(A), jnp.asarray(B), geometry.Box(C, H, rot)))
        got = float(symbolic(A, B, C, H, rot))
        assert abs(got - want) <= 1e-9, (i, got, want)


def test_segment_point_distance_equals_geometry():
    a, b, p = (ca.SX.sym(n, 3) for n in "abp")
    symbolic = ca.Function("d", [a, b, p], [casadi_reference.segment_point_distance(a, b, p)])
    r = np.random.default_rng(1)
    for A, B in _segments(r, 100):
        p0 = r.normal(size=3) * 0.4
        want = float(geometry.segment_point_distance(jnp.asarray(A), jnp.asarray(B),
                                                     jnp.asarray(p0)))
        assert abs(float(symbolic(A, B, p0)) - want) <= 1e-9


def problem(seed):
    x0, d, o = random_problem(seed)
    # radii (Np, S), the same at every step: CasADi's model takes (S,)
    live = o.moved(o.spheres.center, o.spheres.radius[0])
    return casadi_reference.Problem(np.asarray(x0), np.asarray(d), jax.tree.map(np.asarray, live)
                                    ), (x0, d, o)


CONFIGS = {"paper": nmpc.NMPCConfig.paper(),
           "soft_only": nmpc.NMPCConfig.soft_only(),
           # every weight of the cost non-zero: a term the mirror lacks shows in its cost
           "extras": nmpc.NMPCConfig.paper(**{w: 0.3 + 0.5 * i for i, w in enumerate(nmpc.WEIGHTS)},
                                           v_min=(-12.0,) * 4, Nc=3)}


@pytest.mark.parametrize("sym", [ca.SX, ca.MX], ids=["SX", "MX"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_casadi_cost_and_constraints_equal_nmpc(name, sym):
    """The whole problem: cost = nmpc.prediction_cost and constraints = nmpc.constraints (all
    Np (8 + P) rows: the velocity bounds and one clearance row per link-obstacle pair), on
    random voltages, to 1e-9; and the NLP's g within [lbg, ubg] is those constraints <= 0."""
    config = CONFIGS[name]
    m = casadi_reference.model(config, P, 1, 1, sym=sym)
    f = ca.Function("f", [m.U, m.p], [m.cost, m.constraints, m.g])
    r = np.random.default_rng(2)
    lo, hi = np.asarray(config.v_min), np.asarray(config.v_max)
    clearance_on = float(config.clearance_constraint) > 0
    for seed in range(4):
        pr, (x0, d, o) = problem(seed)
        U = r.uniform(lo, hi, (config.Nc, 4))
        J, c, g = f(U.ravel(), casadi_reference.parameters(pr))
        pred = nmpc.predict(config, P, jnp.asarray(U), x0, d, o)
        assert abs(float(J) - float(nmpc.prediction_cost(config, pred, jnp.asarray(U)))) <= 1e-9
        want = np.asarray(nmpc.constraints(config, pred))
        pairs = nmpc.pair_count(o)
        assert pairs == casadi_reference.pair_count(1, 1) == 6
        assert want.shape == (config.Np, nmpc.constraint_rows(o)) == (config.Np, 8 + pairs)
        c = np.asarray(c).ravel()
        assert c.shape == (config.Np * (8 + pairs),)
        np.testing.assert_allclose(c, want.ravel(), rtol=0, atol=1e-9)
        # g per step: qd (4) and, when the bound is on, the P pair distances >= d_safe
        per_step = 4 + (pairs if clearance_on else 0)
        g = np.asarray(g).ravel().reshape(config.Np, per_step)
        assert m.lbg.shape == m.ubg.shape == (config.Np * per_step,)
        lbg, ubg = m.lbg.reshape(config.Np, per_step), m.ubg.reshape(config.Np, per_step)
        from_g = [g[:, :4] - ubg[:, :4], lbg[:, :4] - g[:, :4]]
        if clearance_on:
            assert np.all(ubg[:, 4:] == np.inf)
            from_g.append(lbg[:, 4:] - g[:, 4:])
        np.testing.assert_allclose(np.concatenate(from_g, axis=1),
                                   want[:, :8 + (pairs if clearance_on else 0)],
                                   rtol=0, atol=1e-9)


def test_casadi_model_leaves_out_a_masked_slot():
    """A masked obstacle slot constrains nothing: nmpc.py keeps its pairs at FAR (rows far
    from active), and the CasADi model, built for the live slots only (the problems it is
    given: `problems.casadi_problem`), has none of its rows; the live rows are the same."""
    from jaxnmpc.bench.problems import Problems, casadi_problem

    config = CONFIGS["paper"]
    m = casadi_reference.model(config, P, 1, 0)
    f = ca.Function("f", [m.U, m.p], [m.constraints])
    r = np.random.default_rng(5)
    for seed in range(2):
        x0, d, o = random_problem(seed)
        o = o.replace(box_mask=jnp.zeros_like(o.box_mask))
        pr = casadi_problem(Problems(*jax.tree.map(lambda x: x[None], (x0, d, o))), 0)
        assert pr.obstacles.boxes.center.shape == (0, 3) and pr.obstacles.box_count == 0
        U = r.uniform(np.asarray(config.v_min), np.asarray(config.v_max), (config.Nc, 4))
        pred = nmpc.predict(config, P, jnp.asarray(U), x0, d, o)
        want = np.asarray(nmpc.constraints(config, pred))  # (Np, 8 + 3 (1 + 1))
        pairs = want[:, 8:].reshape(config.Np, 3, 2)  # links 2-4, then sphere, box
        np.testing.assert_array_equal(np.asarray(pred.pairs).reshape(config.Np, 3, 2)[:, :, 1],
                                      geometry.FAR)
        assert np.all(pairs[:, :, 1] <= float(config.d_safe) - geometry.FAR)
        live = np.concatenate([want[:, :8], pairs[:, :, 0]], axis=1)
        got = np.asarray(f(U.ravel(), casadi_reference.parameters(pr))).ravel()
        assert got.shape == (config.Np * (8 + 3),)
        np.testing.assert_allclose(got, live.ravel(), rtol=0, atol=1e-9)


def test_ipopt_solves_to_a_feasible_point_no_worse_than_its_start():
    from jaxnmpc.bench import ipopt

    config = nmpc.NMPCConfig.paper()
    solver = casadi_reference.Solver(casadi_reference.model(config, P, 1, 1), "ipopt",
                                     ipopt.OPTIONS)
    pr, (x0, d, o) = problem(2)
    sol, stats = solver.solve(pr)
    assert stats["success"], stats
    pred = nmpc.predict(config, P, jnp.asarray(sol.U), x0, d, o)
    assert float(jnp.max(nmpc.constraints(config, pred))) <= 1e-6
    assert np.all(np.abs(sol.U) <= 24 + 1e-8)
    assert solver.objective(pr, sol.U) <= solver.objective(pr, np.zeros((2, 4)))
    # warm-started at its own solution it stays there
    again, stats = solver.solve(pr, sol)
    assert stats["success"], stats
    np.testing.assert_allclose(again.U, sol.U, atol=1e-5)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_acados_stages_sum_to_the_nmpc_cost(name):
    """The acados peer's OCP (`bench.acados_worker`): its stages' dynamics, costs and clearance,
    rolled out over the horizon with each problem's stage parameters, are `nmpc.py`'s problem
    at N_c = N_p on the sphere-only problem (the previous voltage a state when moves are
    weighted; the desired point of each stage one step after it)."""
    from jaxnmpc.bench import acados_worker

    config = CONFIGS[name].replace(Nc=5)
    st = acados_worker.stage(config, P)
    assert st.moves == (float(config.move_weight) > 0)  # soft_only has none
    f = ca.Function("f", [st.x, st.u, st.p], [st.next_x, st.cost, st.terminal_cost,
                                               st.clearance, st.pairs])
    assert st.pairs.shape == (acados_worker.PAIRS, 1)
    r = np.random.default_rng(3)
    lo, hi = np.asarray(config.v_min), np.asarray(config.v_max)
    for seed in range(3):
        x0, d, o = random_problem(seed)
        o = o.replace(box_mask=jnp.zeros_like(o.box_mask))
        U = r.uniform(lo, hi, (config.Np, 4))
        p = acados_worker.stage_parameters(config, np.asarray(d),
                                           np.asarray(o.spheres.center[:, 0]),
                                           float(o.spheres.radius[0, 0]))
        x, J, do = np.concatenate([np.asarray(x0), np.zeros(st.x.shape[0] - 8)]), 0.0, []
        pairs = []
        for j in range(config.Np):
            x_next, cost, _, clearance, _ = f(x, U[j], p[j])
            J, x = J + float(cost), np.asarray(x_next).ravel()
            at_next = f(x, U[j], p[j + 1])
            do.append(float(at_next[3]))
            pairs.append(np.asarray(at_next[4]).ravel())
        J += float(f(x, U[-1], p[-1])[2])
        pred = nmpc.predict(config, P, jnp.asarray(U), x0, d, o)
        assert abs(J - float(nmpc.prediction_cost(config, pred, jnp.asarray(U)))) <= 1e-9
        np.testing.assert_allclose(do, np.asarray(pred.do), rtol=0, atol=1e-9)
        # the bound's rows: links 2-4 to the sphere, nmpc.py's sphere columns (the masked box's
        # read FAR, never active: the acados OCP has no row for them)
        by_link = np.asarray(pred.pairs).reshape(config.Np, 3, 2)
        np.testing.assert_array_equal(by_link[:, :, 1], geometry.FAR)
        np.testing.assert_allclose(np.stack(pairs), by_link[:, :, 0], rtol=0, atol=1e-9)
