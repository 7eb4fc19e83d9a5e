"""Reverse mode through every solver iteration (`differentiation="unrolled"`): exact for the
iterations as run, whether converged or not. Its own file: the slowest compile of the suite,
which a second test worker then overlaps with the rest."""

import jax.numpy as jnp
import numpy as np
from helpers import gradient_check

from jaxnmpc import geometry, nmpc
from jaxnmpc.scenarios import random_problem as instance


def test_unrolled_gradient_matches_finite_differences():
    """(~30 s under load: reverse mode through three SQP iterations and their QPs, the one check
    of a solve's unrolled derivative against central differences.)"""
    config = nmpc.NMPCConfig.soft_only(iterations=3, qp_iterations=8,
                                       differentiation="unrolled")
    x0, d, _ = instance(4)
    sphere = geometry.Obstacles.create([geometry.Sphere(np.array([0.5, 0.0, -0.1]), 0.1)], [])
    o = sphere.replace_stacked(spheres=sphere.spheres.replace_stacked(
        center=jnp.broadcast_to(jnp.array([0.5, 0.0, -0.1]), (5, 1, 3))))
    gradient_check(config, x0, d, o, rtol=1e-4)
