import appendix_formulas as appendix
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxnmpc import compiler, dynamics
from jaxnmpc.params import ArmParams

RNG = np.random.default_rng(42)
step = compiler.jit(dynamics.discrete_step, static_argnames=("substeps", "method"))
QS = RNG.uniform(-np.pi, np.pi, (8, 4))
QDS = RNG.normal(size=(8, 4))
# jitted once: eagerly each derivative below would dispatch (and compile) op by op, per point
mass_hessian = compiler.jit(jax.hessian(
    lambda params, q, v: dynamics.kinetic_energy(params, q, v, rotors=False), argnums=2))
mass_matrix = compiler.jit(dynamics.mass_matrix)
mass_rate = compiler.jit(lambda params, q, qd: jax.jvp(
    lambda x: dynamics.mass_matrix(params, x), (q,), (qd,))[1])
coriolis_matrix = compiler.jit(dynamics.coriolis_matrix)
bias_forces = compiler.jit(dynamics.bias_forces)
gravity = compiler.jit(dynamics.gravity)


def _np(params):
    return np.asarray(params.masses), np.asarray(params.lengths), float(params.g)


def test_mass_matrix_spd_and_symmetric(paper_params):
    for q in QS:
        M = np.asarray(dynamics.mass_matrix(paper_params, jnp.asarray(q)))
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0
        np.testing.assert_allclose(M[0, 1:], 0.0, atol=1e-14)


def test_mass_matrix_matches_hand_derivation(paper_params):
    m, l, _ = _np(paper_params)
    for q in QS:
        np.testing.assert_allclose(dynamics.mass_matrix(paper_params, jnp.asarray(q)),
                                   appendix.derived_mass_matrix(m, l, q), atol=1e-12)


def test_mass_matrix_is_hessian_of_kinetic_energy(paper_params):
    for q, qd in zip(QS[:3], QDS[:3], strict=True):
        H = mass_hessian(paper_params, jnp.asarray(q), jnp.asarray(qd))
        np.testing.assert_allclose(H, mass_matrix(paper_params, jnp.asarray(q)), atol=1e-12)


def test_gravity_is_gradient_of_potential_and_matches_appendix(paper_params):
    m, l, g = _np(paper_params)
    for q in QS[:4]:
        q = jnp.asarray(q)
        eps = 1e-6
        fd = [(dynamics.potential_energy(paper_params, q + eps * e)
               - dynamics.potential_energy(paper_params,
                                           q - eps * e)) / (2 * eps) for e in np.eye(4)]
        np.testing.assert_allclose(dynamics.gravity(paper_params, q), fd, atol=1e-7)
        # (A.1) has no typographical error: the independent printed formula agrees.
        np.testing.assert_allclose(dynamics.gravity(paper_params, q),
                                   appendix.gravity(m, l, g, q), atol=1e-12)


def test_mdot_minus_2c_is_skew(paper_params):
    for q, qd in zip(QS[:4], QDS[:4], strict=True):
        q, qd = jnp.asarray(q), jnp.asarray(qd)
        mdot = mass_rate(paper_params, q, qd)
        C = coriolis_matrix(paper_params, q, qd)
        S = mdot - 2 * C
        np.testing.assert_allclose(S, -S.T, atol=1e-12)
        np.testing.assert_allclose(C @ qd + gravity(paper_params, q),
                                   bias_forces(paper_params, q, qd), atol=1e-12)


def _monomials(f):
    """Coefficients of qd_i qd_j (i <= j) of a function quadratic in qd, (n, 10)."""
    H = 0.5 * jax.hessian(f)(jnp.zeros(4))
    iu = np.triu_indices(4)
    scale = np.where(iu[0] == iu[1], 1.0, 2.0)
    return np.asarray(H)[:, iu[0], iu[1]] * scale


def test_appendix_differs_from_derivation_where_documented(paper_params):
    """docs/model.md lists each appendix entry that differs; this pins that list."""
    m, l, _ = _np(paper_params)
    q = QS[0]
    M_paper = appendix.mass_matrix(m, l, q)
    M = np.asarray(dynamics.mass_matrix(paper_params, jnp.asarray(q)))
    wrong_m = {(i, j) for i in range(4) for j in range(i, 4)
               if abs(M_paper[i, j] - M[i, j]) > 1e-6}
    assert wrong_m == {(1, 1), (1, 2), (1, 3)}
    # The missing factor is cos(q3 + q4) on each m4 l2 l4 term.
    c34 = np.cos(q[2] + q[3])
    m4, l2, l4 = m[3], l[1], l[3]
    np.testing.assert_allclose(M[1, 1] - M_paper[1, 1], m4 * l2 * l4 * (c34 - 1), atol=1e-12)
    np.testing.assert_allclose(M[1, 2] - M_paper[1, 2], m4 * l2 * l4 * (c34 - 1) / 2, atol=1e-12)
    np.testing.assert_allclose(M[1, 3] - M_paper[1, 3], m4 * l2 * l4 * (c34 - 1) / 2, atol=1e-12)

    qj = jnp.asarray(q)
    derived = _monomials(jax.jit(lambda v: dynamics.bias_forces(paper_params, qj, v)))  # nested
    printed = _printed_monomials(m, l, q)
    names = [f"qd{i + 1}qd{j + 1}" for i, j in zip(*np.triu_indices(4), strict=True)]
    wrong_c = {(k + 1, names[n]) for k in range(4) for n in range(10)
               if abs(derived[k, n] - printed[k, n]) > 1e-6}
    assert wrong_c == DOCUMENTED_C_DIFFERENCES


# (row of C, velocity monomial) pairs where (A.3) differs from the derivation (docs/model.md).
DOCUMENTED_C_DIFFERENCES = {
    (1, "qd1qd2"), (1, "qd1qd3"), (1, "qd1qd4"),
    (2, "qd1qd1"), (2, "qd2qd3"), (2, "qd2qd4"), (2, "qd3qd3"), (2, "qd3qd4"), (2, "qd4qd4"),
    (3, "qd2qd2"),
    (4, "qd2qd2"), (4, "qd2qd3"), (4, "qd3qd4"),
}


def _printed_monomials(m, l, q):
    """Coefficients of the printed (A.3), a quadratic form in qd, by polarisation: (4, 10)."""
    e = np.eye(4)
    cols = []
    for i, j in zip(*np.triu_indices(4), strict=True):
        if i == j:
            cols.append(appendix.coriolis(m, l, q, e[i]))
        else:
            cols.append(appendix.coriolis(m, l, q, e[i] + e[j]) - appendix.coriolis(m, l, q, e[i])
                        - appendix.coriolis(m, l, q, e[j]))
    return np.stack(cols, axis=1)


def test_actuator_steady_state_speed(paper_params):
    """At constant V and no load, qd -> r K_T V / (R_a (B_m + K_E K_T / R_a)) (docs/model.md)."""
    p = paper_params.replace(viscous=jnp.zeros(4), g=0.0)
    V = jnp.full(4, 24.0)
    x = jnp.zeros(8).at[:4].set(jnp.array([0.0, 0.0, 0.0, 0.0]))
    x = compiler.jit(lambda x: dynamics.rollout(p, x, jnp.tile(V, (120, 1)), 0.5, 4)[-1])(x)
    k_eff = p.B_m + p.K_E * p.K_T / p.R_a
    expected = p.gear * p.K_T * V / (p.R_a * k_eff)
    # joints 3-4 spin fast enough for Coriolis coupling to shift them by under 1%
    np.testing.assert_allclose(x[4:], expected, rtol=1e-2)


def test_energy_conserved_unactuated_undamped():
    p = ArmParams.paper(K_E=[0.0] * 4, B_m=[0.0] * 4, viscous=[0.0] * 4)
    x0 = jnp.array([0.2, 0.5, -0.3, 0.4, 0.05, -0.1, 1.0, -2.0])

    def energy(x):
        return dynamics.kinetic_energy(p, x[:4], x[4:]) + dynamics.potential_energy(p, x[:4])

    xs = compiler.jit(lambda x: dynamics.rollout(p, x, jnp.zeros((200, 4)), 0.5, 4))(x0)  # 100 s
    e = jax.vmap(energy)(xs)
    drift = float(jnp.max(jnp.abs(e - energy(x0))) / energy(x0))
    assert drift < 1e-6, drift


def test_rigid_arm_energy_conserved_fine_steps():
    """The links alone (rotors removed), a stiffer pendulum: energy drift < 1e-5 over 10 s."""
    p = ArmParams.paper(K_E=[0.0] * 4, B_m=[0.0] * 4, viscous=[0.0] * 4, J_m=[1e-12] * 4)
    x0 = jnp.array([0.2, 0.5, -0.3, 0.4, 0.0, 0.0, 0.0, 0.0])

    def energy(x):
        return dynamics.kinetic_energy(p, x[:4], x[4:]) + dynamics.potential_energy(p, x[:4])

    xs = compiler.jit(lambda x: dynamics.rollout(p, x, jnp.zeros((20, 4)), 0.5, 250))(x0)
    e = jax.vmap(energy)(xs)
    scale = float(dynamics.potential_energy(p, x0[:4]) - dynamics.potential_energy(p, jnp.array(
        [0.0, -np.pi / 2, 0.0, 0.0])))
    assert float(jnp.max(jnp.abs(e - energy(x0)))) / scale < 1e-5


def test_rk4_converges_at_order_four(paper_params):
    x0 = jnp.array([0.1, 0.4, -0.5, 0.6, 0.1, -0.2, 1.5, -1.0])
    V = jnp.array([10.0, -5.0, 20.0, -24.0])
    ref = step(paper_params, x0, V, 0.5, 256)
    errs = [float(jnp.max(jnp.abs(step(paper_params, x0, V, 0.5, n) - ref)))
            for n in (1, 2, 4)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.5), (errs, orders)


def test_euler_variant_is_first_order(paper_params):
    x0 = jnp.array([0.1, 0.4, -0.5, 0.6, 0.1, -0.2, 1.5, -1.0])
    V = jnp.array([10.0, -5.0, 20.0, -24.0])
    ref = step(paper_params, x0, V, 0.5, 64)
    e = [float(jnp.max(jnp.abs(step(paper_params, x0, V, 0.5, n, "euler") - ref)))
         for n in (8, 16)]
    assert 1.7 < e[0] / e[1] < 2.3


def test_check_grads_discrete_step(paper_params):
    x0 = jnp.array([0.1, 0.4, -0.5, 0.6, 0.1, -0.2, 1.5, -1.0])
    V = jnp.array([10.0, -5.0, 20.0, -24.0])
    # jax.jit: check_grads transforms f, and compiler.jit's options are for top-level programs
    f = jax.jit(lambda p, x, v: dynamics.discrete_step(p, x, v, 0.5))
    check_grads(lambda x, v: f(paper_params, x, v), (x0, V), order=1, modes=["fwd", "rev"])
    check_grads(lambda p: f(p, x0, V), (paper_params,), order=1, modes=["rev"])


def test_vmap_discrete_step_equals_loop(paper_params):
    xs = jnp.asarray(RNG.normal(size=(4, 8)))
    Vs = jnp.asarray(RNG.uniform(-24, 24, (4, 4)))
    batched_step = compiler.jit(jax.vmap(dynamics.discrete_step, (None, 0, 0, None)))
    batched = batched_step(paper_params, xs, Vs, 0.5)
    for x, v, b in zip(xs, Vs, batched, strict=True):
        np.testing.assert_allclose(step(paper_params, x, v, 0.5), b, atol=1e-12)


def test_float32_works(paper_params):
    p = paper_params.astype(jnp.float32)
    x = step(p, jnp.zeros(8, jnp.float32), jnp.ones(4, jnp.float32), jnp.float32(0.5))
    assert x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(x)))


@pytest.mark.parametrize("field,value", [("masses", [1.0, -0.5, 0.4, 0.3]),
                                         ("lengths", [1.0, 0.5, float("nan"), 0.3]),
                                         ("gear", [0.01, 0.01, 0.1]),
                                         ("B_m", [-1.0] * 4)])
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ArmParams.paper(**{field: value})


def test_bias_forces_match_lagrangian_by_autodiff(paper_params):
    """Second derivation: h = d/dt(dT/dqd) - dT/dq + dV/dq with qdd = 0, all by autodiff of the
    energies computed from point velocities (kinetic_energy never touches the closed form)."""

    def lagrangian_bias(q, qd):
        def dT_dqd(x):
            return jax.grad(lambda v: dynamics.kinetic_energy(paper_params, x, v, rotors=False))(qd)

        ddt = jax.jvp(dT_dqd, (q,), (qd,))[1]
        dT_dq = jax.grad(lambda x: dynamics.kinetic_energy(paper_params, x, qd, rotors=False))(q)
        dV_dq = jax.grad(lambda x: dynamics.potential_energy(paper_params, x))(q)
        return ddt - dT_dq + dV_dq

    ref = compiler.jit(lagrangian_bias)
    fast = compiler.jit(lambda q, qd: dynamics.bias_forces(paper_params, q, qd))
    for q, qd in zip(QS, QDS, strict=True):
        np.testing.assert_allclose(fast(jnp.asarray(q), jnp.asarray(qd)),
                                   ref(jnp.asarray(q), jnp.asarray(qd)), atol=1e-12)
