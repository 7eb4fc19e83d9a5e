"""Rigid-body and actuator dynamics of the arm (paper eq. 2), derived in docs/model.md.

Links 2-4 are uniform thin rods. A rod's points are affine in its arc parameter, so its kinetic
energy is exactly (m / 6) (|v_a|^2 + v_a . v_b + |v_b|^2) in the velocities of its two ends; the
mass matrix follows from the end-point Jacobians and has M(1, j) = 0 for j > 1. Link 1 only spins
about its own vertical axis, with the inertia (2/3) m_1 l_1^2 that the paper's M(1, 1) states.

Actuators: q = r theta_m (joint angle = gear ratio x motor angle), armature inductance neglected.
Multiplying the motor equation by r gives eq. (2) with theta = q and Gamma = R = diag(r):
    (J_m + R^2 M) qdd + (B_m + K_E K_T / R_a) qd + R^2 (C + G + D) = R K_T V / R_a.
It is solved here in the symmetric form obtained by dividing by r^2.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc.kinematics import joint_positions
from jaxnmpc.params import ArmParams

__all__ = ["bias_forces", "coriolis_matrix", "discrete_step", "effective_inertia", "friction",
           "gravity", "JAX_MATH", "joint_acceleration", "kinetic_energy", "mass_matrix", "Math",
           "Method", "potential_energy", "rollout", "state_derivative"]


class _Model(NamedTuple):
    """Constants of the closed-form model, derived from ArmParams once per step (docs/model.md).

    Keeping them out of the RK4 stages keeps the traced program small, which is what bounds
    compile time once a rollout is differentiated.
    """

    A: jax.Array  # P22 = A + 2B c3 + 2C c34 + 2D c4
    B: jax.Array
    C: jax.Array
    D: jax.Array
    E: jax.Array  # P23 = E + B c3 + C c34 + 2D c4;  P33 = E + 2D c4
    F: jax.Array  # P24 = F + C c34 + D c4;  P34 = F + D c4;  P44 = F
    I1: jax.Array  # (2/3) m1 l1^2, link 1 about the vertical axis
    m: tuple  # m2, m3, m4
    l: tuple  # l2, l3, l4
    wg: tuple  # gravity weights g (m2 + m3)/2, g (m3 + m4)/2, g m4 / 2


def _model(params: ArmParams) -> _Model:
    m1, m2, m3, m4 = (params.masses[i] for i in range(4))
    l1, l2, l3, l4 = (params.lengths[i] for i in range(4))
    g = params.g
    return _Model(
        A=m2 * l2**2 / 3 + m3 * (l2**2 + l3**2 / 3) + m4 * (l2**2 + l3**2 + l4**2 / 3),
        B=(m3 / 2 + m4) * l2 * l3,
        C=m4 * l2 * l4 / 2,
        D=m4 * l3 * l4 / 2,
        E=m3 * l3**2 / 3 + m4 * (l3**2 + l4**2 / 3),
        F=m4 * l4**2 / 3,
        I1=2.0 / 3.0 * m1 * l1**2,
        m=(m2, m3, m4),
        l=(l2, l3, l4),
        wg=(g * (m2 + m3) / 2, g * (m3 + m4) / 2, g * m4 / 2),
    )


class Math(NamedTuple):
    """The few functions the closed-form model calls besides arithmetic: JAX's by default,
    another library's to build the same formulas in its symbols (bench/casadi_reference.py)."""

    cos: object
    sin: object
    tanh: object
    stack: object  # a sequence of scalars -> a vector


JAX_MATH = Math(jnp.cos, jnp.sin, jnp.tanh, jnp.stack)


def _trig(q2, q3, q4, math: Math = JAX_MATH):
    """cos and sin of q3, q4, q3 + q4 and of the absolute link angles q2, q2+q3, q2+q3+q4.

    Three sin/cos pairs are evaluated; the sums follow by the addition formulas.
    """
    c2, s2 = math.cos(q2), math.sin(q2)
    c3, s3 = math.cos(q3), math.sin(q3)
    c4, s4 = math.cos(q4), math.sin(q4)
    c34, s34 = c3 * c4 - s3 * s4, s3 * c4 + c3 * s4
    c23, s23 = c2 * c3 - s2 * s3, s2 * c3 + c2 * s3
    c234, s234 = c23 * c4 - s23 * s4, s23 * c4 + c23 * s4
    return (c3, s3, c4, s4, c34, s34), (c2, c23, c234), (s2, s23, s234)


class _Terms(NamedTuple):
    """Configuration-dependent terms, all scalars (a vmapped batch fuses into flat loops)."""

    m11: jax.Array  # M11
    dm11: tuple  # d M11 / d (q2, q3, q4)
    P: tuple  # (p22, p23, p24, p33, p34, p44), the 3 x 3 block of joints 2-4
    dP3: tuple  # d P / d q3, same layout
    dP4: tuple  # d P / d q4
    G: tuple  # G2, G3, G4 (G1 = 0)


def _terms(model: _Model, q2, q3, q4, math: Math = JAX_MATH) -> _Terms:
    (c3, s3, c4, s4, c34, s34), (ca, cb, cc), (sa, sb, sc) = _trig(q2, q3, q4, math)
    l2, l3, l4 = model.l
    m2, m3, m4 = model.m
    r1 = l2 * ca
    r2 = r1 + l3 * cb
    r3 = r2 + l4 * cc
    z1 = l2 * sa
    z2 = z1 + l3 * sb
    z3 = z2 + l4 * sc
    m11 = model.I1 + (m2 * r1**2 + m3 * (r1**2 + r1 * r2 + r2**2)
                      + m4 * (r2**2 + r2 * r3 + r3**2)) / 3
    # joint k turns every point beyond its pivot: d rho_j / d q_k = -(z_j - z_pivot)
    f1 = (2 * m2 * r1 + m3 * (2 * r1 + r2)) / 3
    f2 = (m3 * (r1 + 2 * r2) + m4 * (2 * r2 + r3)) / 3
    f3 = m4 * (r2 + 2 * r3) / 3
    dm11 = (-(f1 * z1 + f2 * z2 + f3 * z3), -(f2 * (z2 - z1) + f3 * (z3 - z1)), -f3 * (z3 - z2))
    A, B, C, D, E, F = model.A, model.B, model.C, model.D, model.E, model.F
    P = (A + 2 * B * c3 + 2 * C * c34 + 2 * D * c4, E + B * c3 + C * c34 + 2 * D * c4,
         F + C * c34 + D * c4, E + 2 * D * c4, F + D * c4, F)
    dP3 = (-2 * B * s3 - 2 * C * s34, -B * s3 - C * s34, -C * s34, 0.0, 0.0, 0.0)
    dP4 = (-2 * C * s34 - 2 * D * s4, -C * s34 - 2 * D * s4, -C * s34 - D * s4, -2 * D * s4,
           -D * s4, 0.0)
    # d z_j / d q_k = rho_j - rho_pivot
    w1, w2, w3 = model.wg
    G = (w1 * r1 + w2 * r2 + w3 * r3, w2 * (r2 - r1) + w3 * (r3 - r1), w3 * (r3 - r2))
    return _Terms(m11, dm11, P, dP3, dP4, G)


def _sym_matvec(p, w):
    p22, p23, p24, p33, p34, p44 = p
    return (p22 * w[0] + p23 * w[1] + p24 * w[2], p23 * w[0] + p33 * w[1] + p34 * w[2],
            p24 * w[0] + p34 * w[1] + p44 * w[2])


def _sym_solve(p, b):
    """Solve P x = b for a symmetric positive definite 3 x 3 P by cofactors (scalars)."""
    p22, p23, p24, p33, p34, p44 = p
    c00 = p33 * p44 - p34 * p34
    c01 = p34 * p24 - p23 * p44
    c02 = p23 * p34 - p33 * p24
    c11 = p22 * p44 - p24 * p24
    c12 = p23 * p24 - p22 * p34
    c22 = p22 * p33 - p23 * p23
    det = p22 * c00 + p23 * c01 + p24 * c02
    return ((c00 * b[0] + c01 * b[1] + c02 * b[2]) / det,
            (c01 * b[0] + c11 * b[1] + c12 * b[2]) / det,
            (c02 * b[0] + c12 * b[1] + c22 * b[2]) / det)


def _bias(t: _Terms, qd):
    """C(q, qd) qd + G(q) as four scalars, the Lagrangian terms in closed form:

    h1 = (dM11/dt) qd1,   h_p = (dP/dt) qd_p - (1/2) d(qd_p^T P qd_p)/dq_p - (1/2) dM11/dq_p qd1^2.
    """
    d1, w = qd[0], (qd[1], qd[2], qd[3])
    a3, a4 = _sym_matvec(t.dP3, w), _sym_matvec(t.dP4, w)
    quad3 = w[0] * a3[0] + w[1] * a3[1] + w[2] * a3[2]
    quad4 = w[0] * a4[0] + w[1] * a4[1] + w[2] * a4[2]
    half_d1sq = 0.5 * d1**2
    return (
        (t.dm11[0] * w[0] + t.dm11[1] * w[1] + t.dm11[2] * w[2]) * d1,
        a3[0] * w[1] + a4[0] * w[2] - half_d1sq * t.dm11[0] + t.G[0],
        a3[1] * w[1] + a4[1] * w[2] - 0.5 * quad3 - half_d1sq * t.dm11[1] + t.G[1],
        a3[2] * w[1] + a4[2] * w[2] - 0.5 * quad4 - half_d1sq * t.dm11[2] + t.G[2],
    )


def _terms_of(params: ArmParams, q):
    return _terms(_model(params), q[1], q[2], q[3])


def mass_matrix(params: ArmParams, q: jax.Array) -> jax.Array:
    """Link inertia matrix M(q), (4, 4), symmetric positive definite (rotors excluded)."""
    t = _terms_of(params, q)
    p22, p23, p24, p33, p34, p44 = (jnp.asarray(p, t.m11.dtype) for p in t.P)
    z = jnp.zeros_like(t.m11)
    return jnp.stack([jnp.stack([t.m11, z, z, z]), jnp.stack([z, p22, p23, p24]),
                      jnp.stack([z, p23, p33, p34]), jnp.stack([z, p24, p34, p44])])


def gravity(params: ArmParams, q: jax.Array) -> jax.Array:
    """G(q) = d potential / d q, (4,) [N m]."""
    t = _terms_of(params, q)
    return jnp.stack([jnp.zeros_like(t.m11), *t.G])


def potential_energy(params: ArmParams, q: jax.Array) -> jax.Array:
    """Gravitational energy of links 2-4 (link 1 does not move), scalar [J]."""
    z = joint_positions(params, q)[:, 2]
    return params.g * jnp.sum(params.masses[1:] * 0.5 * (z[:-1] + z[1:]))


def kinetic_energy(params: ArmParams, q, qd, rotors: bool = True) -> jax.Array:
    """Kinetic energy from the joint-point velocities, scalar [J]; independent of `mass_matrix`.

    A thin rod's points are affine in arc length, so its energy is (m/6)(|va|^2 + va.vb + |vb|^2);
    link 1 spins with inertia (2/3) m1 l1^2; each rotor turns at qd / r.
    """
    v = jax.jvp(lambda x: joint_positions(params, x), (q,), (qd,))[1]  # (4, 3)
    va, vb = v[:-1], v[1:]
    rods = jnp.sum(params.masses[1:] / 6.0 * jnp.sum(va * va + va * vb + vb * vb, axis=1))
    t = rods + 0.5 * (2.0 / 3.0) * params.masses[0] * params.lengths[0] ** 2 * qd[0] ** 2
    if rotors:
        t = t + 0.5 * jnp.sum(params.J_m * (qd / params.gear) ** 2)
    return t


def coriolis_matrix(params: ArmParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Christoffel-symbol Coriolis matrix C(q, qd), (4, 4), with C qd the Coriolis forces.

    With this choice d/dt M - 2 C is skew-symmetric. For analysis, not the hot path.
    """
    dm = jax.jacfwd(mass_matrix, argnums=1)(params, q)  # dm[k, j, i] = d M_kj / d q_i
    gamma = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 1, 0)))
    return jnp.sum(gamma * qd[None, None, :], axis=2)


def bias_forces(params: ArmParams, q: jax.Array, qd: jax.Array) -> jax.Array:
    """C(q, qd) qd + G(q), (4,) [N m]; friction excluded."""
    return jnp.stack(_bias(_terms_of(params, q), qd))


def friction(params: ArmParams, qd: jax.Array, math: Math = JAX_MATH) -> jax.Array:
    """Joint friction D(qd), (4,) [N m]: viscous plus tanh-smoothed Coulomb."""
    return params.viscous * qd + params.coulomb * math.tanh(qd / params.coulomb_speed)


def effective_inertia(params: ArmParams, q: jax.Array) -> jax.Array:
    """M(q) + J_m / r^2, the joint-side inertia with the rotors reflected by the gears: (4, 4)."""
    return mass_matrix(params, q) + jnp.diag(params.J_m / params.gear**2)


def joint_acceleration(params: ArmParams, q, qd, V, math: Math = JAX_MATH) -> jax.Array:
    """Joint accelerations from eq. (2), (4,) [rad/s^2].

    Args:
      params: arm parameters.
      q: (4,) joint angles [rad].
      qd: (4,) joint velocities [rad/s].
      V: (4,) armature voltages [V].
      math: the library whose functions the formulas use (`Math`): JAX's, or with NumPy
        params another's symbols (the CasADi mirror's).
    """
    return _acceleration(params, _model(params), q, qd, V, math)


def _acceleration(params: ArmParams, model: _Model, q, qd, V, math: Math = JAX_MATH):
    """(4,) joint accelerations (`joint_acceleration`) from the model's constants; with another
    `math` and numeric params, the same formulas in that library's symbols."""
    r = params.gear
    reflected = params.J_m / r**2
    t = _terms(model, q[1], q[2], q[3], math)
    h = _bias(t, qd)
    rhs = (params.K_T * V / (params.R_a * r)
           - (params.B_m + params.K_E * params.K_T / params.R_a) * qd / r**2
           - friction(params, qd, math))
    # M + J_m / r^2 keeps M's block structure: M(1, j) = 0 for j > 1.
    p22, p23, p24, p33, p34, p44 = t.P
    P = (p22 + reflected[1], p23, p24, p33 + reflected[2], p34, p44 + reflected[3])
    x1 = (rhs[0] - h[0]) / (t.m11 + reflected[0])
    x2, x3, x4 = _sym_solve(P, (rhs[1] - h[1], rhs[2] - h[2], rhs[3] - h[3]))
    return math.stack([x1, x2, x3, x4])


def state_derivative(params: ArmParams, x: jax.Array, V: jax.Array) -> jax.Array:
    """dx/dt for the state x = (q, qd), (8,)."""
    return _derivative(params, _model(params), x, V)


def _derivative(params: ArmParams, model: _Model, x, V):
    q, qd = x[:4], x[4:]
    return jnp.concatenate([qd, _acceleration(params, model, q, qd, V)])


Method = Literal["rk4", "euler"]


def discrete_step(
    params: ArmParams, x: jax.Array, V: jax.Array, dt, substeps: int = 1, method: Method = "rk4"
) -> jax.Array:
    """f_d of eq. (6): the state after one sampling period with V held constant (zero-order hold).

    Args:
      params: arm parameters.
      x: (8,) state (q, qd).
      V: (4,) voltages, held over the period.
      dt: sampling period T [s] (traced).
      substeps: static number of integration substeps of length dt / substeps.
      method: "rk4" (default), or "euler": the paper's backward-difference form, which sets
        qd(k+1) = (q(k+1) - q(k)) / h, i.e. semi-implicit Euler.

    Returns:
      (8,) state at t + dt.
    """
    h = dt / substeps
    model = _model(params)

    # The four stages run as a scan so the model appears once in the program: a quarter of the
    # compile time of the unrolled form once a rollout is differentiated, the same run time.
    offsets = jnp.array([0.0, 0.5, 0.5, 1.0], x.dtype) * h
    weights = jnp.array([1.0, 2.0, 2.0, 1.0], x.dtype) * (h / 6.0)

    def rk4(x, _):
        def stage(carry, coef):
            slope, total = carry
            offset, weight = coef
            slope = _derivative(params, model, x + offset * slope, V)
            return (slope, total + weight * slope), None

        (_, total), _ = jax.lax.scan(stage, (jnp.zeros_like(x), x), (offsets, weights))
        return total, None

    def euler(x, _):
        q, qd = x[:4], x[4:]
        qd = qd + h * _acceleration(params, model, q, qd, V)
        return jnp.concatenate([q + h * qd, qd]), None

    body = rk4 if method == "rk4" else euler
    if substeps == 1:
        return body(x, None)[0]
    return jax.lax.scan(body, x, None, length=substeps)[0]


def rollout(params: ArmParams, x0, V_seq, dt, substeps: int = 1, method: Method = "rk4"):
    """States after each move of V_seq: (8,), (K, 4) -> (K, 8)."""

    def body(x, v):
        x = discrete_step(params, x, v, dt, substeps, method)
        return x, x

    return jax.lax.scan(body, x0, V_seq)[1]
