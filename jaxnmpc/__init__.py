"""jaxnmpc: neuro-predictive NMPC of a 4-DOF redundant manipulator, in pure JAX."""

from jaxnmpc.cache import enable_compilation_cache
from jaxnmpc.params import ArmParams

__all__ = ["ArmParams", "enable_compilation_cache"]
__version__ = "0.1.0"
