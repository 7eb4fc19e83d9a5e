"""Physical parameters of the 4-DOF arm and its DC servomotors (paper Tables 1-2).

Every number is a traced pytree leaf, so `jax.grad` can differentiate a closed-loop objective with
respect to masses, lengths, motor constants or gear ratios. Arrays have shape (4,), one entry per
joint / link; link 1 is the vertical column below the shoulder, links 2-4 move in the vertical
plane turned by joint 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxnmpc._pytree import leaf, pytree_dataclass

__all__ = ["ArmParams", "JOINTS", "SAMPLING_PERIOD"]

SAMPLING_PERIOD = 0.5  # [s] T of the paper's experiments (Sec. 5)
JOINTS = (4,)  # the shape of a per-joint (per-link) parameter


@pytree_dataclass
class ArmParams:
    """Arm and motor parameters. All fields are traced leaves.

    Attributes:
      lengths: (4,) link lengths l_1..l_4 [m].
      masses: (4,) link masses m_1..m_4 [kg].
      R_a: (4,) armature resistances [ohm].
      K_E: (4,) back-EMF constants [V s/rad] (0 allowed: an unpowered, undamped study).
      K_T: (4,) torque constants [N m/A].
      B_m: (4,) motor viscous damping [N m s/rad], on the motor shaft.
      J_m: (4,) motor rotor inertias [kg m^2], on the motor shaft.
      gear: (4,) gear ratios r = joint speed / motor speed (paper's R = Gamma: 1/100, 1/10).
      viscous: (4,) joint viscous friction [N m s/rad], on the joint side (paper's D; not given).
      coulomb: (4,) joint Coulomb friction [N m], smoothed by tanh(qd / coulomb_speed).
      coulomb_speed: () velocity scale of the tanh smoothing [rad/s].
      radii: (4,) capsule radii of links 1-4 [m] (the paper gives no thickness).
      g: () gravitational acceleration [m/s^2].
    """

    lengths: jax.Array = leaf(shape=JOINTS, positive=True)
    masses: jax.Array = leaf(shape=JOINTS, positive=True)
    R_a: jax.Array = leaf(shape=JOINTS, positive=True)
    K_E: jax.Array = leaf(shape=JOINTS, nonnegative=True)
    K_T: jax.Array = leaf(shape=JOINTS, positive=True)
    B_m: jax.Array = leaf(shape=JOINTS, nonnegative=True)
    J_m: jax.Array = leaf(shape=JOINTS, positive=True)
    gear: jax.Array = leaf(shape=JOINTS, positive=True)
    viscous: jax.Array = leaf(shape=JOINTS, nonnegative=True)
    coulomb: jax.Array = leaf(shape=JOINTS, nonnegative=True)
    coulomb_speed: jax.Array = leaf(shape=(), positive=True)
    radii: jax.Array = leaf(shape=JOINTS, positive=True)
    g: jax.Array = leaf(shape=(), nonnegative=True)

    @classmethod
    def paper(cls, **overrides) -> ArmParams:
        """Tables 1 and 2 of the paper plus the documented choices for what it leaves open.

        Friction: 0.05 N m s/rad viscous per joint and no Coulomb term. Seen from the motor it is
        scaled by r^2 (1e-4 to 1e-2), so it is tiny beside B_m + K_E K_T / R_a = 0.060 and only
        keeps the rigid-body model dissipative. Radii: 5 cm column, 4, 3, 2.5 cm links
        (docs/model.md).
        """
        values = dict(
            lengths=[1.0, 0.5, 0.4, 0.3],
            masses=[1.0, 0.5, 0.4, 0.3],
            R_a=[6.51] * 4,
            K_E=[0.7] * 4,
            K_T=[0.5] * 4,
            B_m=[64e-4] * 4,
            J_m=[0.2] * 4,
            gear=[0.01, 0.01, 0.1, 0.1],
            viscous=[0.05] * 4,
            coulomb=[0.0] * 4,
            coulomb_speed=0.01,
            radii=[0.05, 0.04, 0.03, 0.025],
            g=9.81,
        )
        values.update(overrides)
        return cls(**values)

    def astype(self, dtype) -> ArmParams:
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)
