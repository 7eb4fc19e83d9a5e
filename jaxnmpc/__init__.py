"""jaxnmpc: neuro-predictive NMPC of a 4-DOF redundant manipulator, in pure JAX."""

from jaxnmpc.params import ArmParams

__all__ = ["ArmParams"]
__version__ = "0.1.0"
