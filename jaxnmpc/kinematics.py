"""Forward kinematics of the 4-DOF arm (paper eq. 1).

Joint 1 turns the arm about the vertical axis; joints 2-4 are parallel horizontal axes, so links
2-4 move in the vertical plane at azimuth q_1. The shoulder (joint 2) is the origin; link 1 is the
column from (0, 0, -l_1) up to it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxnmpc.params import ArmParams

__all__ = ["forward_kinematics", "jacobian", "joint_positions", "link_segments", "manipulability"]


def _planar(params: ArmParams, q: jax.Array):
    """The joints' and tip's horizontal reach rho and height z in the arm's vertical plane,
    shoulder first: two lists of four () arrays [m]."""
    l = params.lengths
    # absolute angles of links 2-4 from the horizontal; explicit sums, since cumsum lowers to a
    # reduce-window that is slow on CPU once nested inside autodiff
    phi2 = q[1]
    phi3 = phi2 + q[2]
    phi4 = phi3 + q[3]
    rho1 = l[1] * jnp.cos(phi2)
    rho2 = rho1 + l[2] * jnp.cos(phi3)
    rho3 = rho2 + l[3] * jnp.cos(phi4)
    z1 = l[1] * jnp.sin(phi2)
    z2 = z1 + l[2] * jnp.sin(phi3)
    z3 = z2 + l[3] * jnp.sin(phi4)
    zero = jnp.zeros_like(rho1)
    return [zero, rho1, rho2, rho3], [zero, z1, z2, z3]


def joint_positions(params: ArmParams, q: jax.Array) -> jax.Array:
    """Shoulder, elbow, wrist and tip positions.

    Args:
      params: arm parameters.
      q: (4,) joint angles [rad].

    Returns:
      (4, 3) positions [m]; row 3 (the tip) is exactly eq. (1).
    """
    rho, z = _planar(params, q)
    rho, z = jnp.stack(rho), jnp.stack(z)
    return jnp.stack([jnp.cos(q[0]) * rho, jnp.sin(q[0]) * rho, z], axis=1)


def link_segments(params: ArmParams, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Axis segments of the four link capsules.

    Returns:
      (start (4, 3), end (4, 3)): link 1 runs from (0, 0, -l_1) to the shoulder, links 2-4 join
      consecutive rows of `joint_positions`.
    """
    p = joint_positions(params, q)
    base = jnp.zeros((1, 3), p.dtype).at[0, 2].set(-params.lengths[0])
    return jnp.concatenate([base, p[:-1]]), p


def forward_kinematics(params: ArmParams, q: jax.Array) -> jax.Array:
    """End-effector position, eq. (1): (4,) angles -> (3,) [m]."""
    return joint_positions(params, q)[-1]


def jacobian(params: ArmParams, q: jax.Array) -> jax.Array:
    """End-effector Jacobian d tip / d q, (3, 4) [m/rad], in closed form: joint 1 swings the
    tip about the vertical axis; joint j = 2..4 turns the tip about its own horizontal axis,
    moving it in the arm's plane by (-dz, drho), (drho, dz) the tip relative to joint j. Every
    prediction and its derivatives carry it: two thirds of autodiff's operations (docs/cache.md);
    tests/test_kinematics.py checks it against jax.jacfwd and central differences."""
    rho, z = _planar(params, q)
    c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
    swing = jnp.stack([-s1 * rho[3], c1 * rho[3], jnp.zeros_like(rho[3])])
    turns = [jnp.stack([-c1 * (z[3] - z[j]), -s1 * (z[3] - z[j]), rho[3] - rho[j]])
             for j in range(3)]
    return jnp.stack([swing, *turns], axis=1)


def manipulability(params: ArmParams, q: jax.Array) -> jax.Array:
    """Yoshikawa's measure sqrt(det(J J^T)) (scalar); zero at a singular configuration."""
    j = jacobian(params, q)
    det = jnp.linalg.det(j @ j.T)
    # zero derivative, not NaN, at a singular pose (a reverse pass would spread the NaN)
    return jnp.where(det > 0, jnp.sqrt(jnp.where(det > 0, det, 1.0)), 0.0)
