"""Reverse mode through every solver iteration (`differentiation="unrolled"`): exact for the
iterations as run, whether converged or not. Its own file: the slowest compile of the suite,
which a second test worker then overlaps with the rest."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import gradient_check, stack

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


@pytest.mark.slow
def test_forward_loops_take_unrolled_s_iterations_and_derivative():
    """"forward" runs "unrolled"'s iterations in while loops that stop with each solve (under
    vmap, with the batch's slowest): the same plans, iteration counts and forward-mode
    derivative in Q, on a batch whose solves stop after different counts, and the implicit
    mode's loops the same plans undifferentiated. (Under `-m slow`: tracing its three
    programs takes ~50 s, warm cache or not.)"""
    import jax

    from jaxnmpc import solver
    from jaxnmpc.params import ArmParams

    params = ArmParams.paper()
    problems = stack([instance(seed) for seed in range(4)])

    def run(differentiation):
        config = nmpc.NMPCConfig.paper(iterations=6, qp_iterations=8,
                                       differentiation=differentiation)

        def plan(Q, x0, d, o):
            res = solver.solve(config.replace(Q=Q), params, x0, d, o)
            return res.U, res.iterations

        def pushed(x0, d, o):
            return jax.jvp(lambda Q: plan(Q, x0, d, o), (config.Q,), (jnp.ones_like(config.Q),))

        (U, iterations), (dU, _) = jax.jit(jax.vmap(pushed))(*problems)
        return U, iterations, dU

    (U_f, it_f, dU_f), (U_u, it_u, dU_u) = run("forward"), run("unrolled")
    assert len(set(np.asarray(it_u).tolist())) > 1  # the solves stop after different counts
    np.testing.assert_array_equal(it_f, it_u)
    np.testing.assert_allclose(U_f, U_u, rtol=0, atol=1e-9)  # [V]
    # what `sensitivity.evaluate`'s runs take: the implicit mode's packed loops, undifferentiated
    implicit = nmpc.NMPCConfig.paper(iterations=6, qp_iterations=8)
    packed = jax.jit(jax.vmap(lambda x0, d, o: solver.solve(implicit, params, x0, d, o)))(
        *problems)
    np.testing.assert_array_equal(packed.iterations, it_u)
    np.testing.assert_allclose(packed.U, U_u, rtol=0, atol=1e-9)
    assert np.max(np.abs(dU_u)) > 1e-3  # a derivative to compare [V per unit of Q]
    np.testing.assert_allclose(dU_f, dU_u, rtol=1e-7, atol=1e-9 * np.max(np.abs(dU_u)))


def test_reverse_mode_through_forward_loops_is_refused_by_name():
    """A "forward" config passes forward mode only: `value_and_grad` in reverse mode names the
    field before anything compiles."""
    import jax

    from jaxnmpc import scenarios, sensitivity
    from jaxnmpc.params import ArmParams

    scene = jax.tree.map(lambda x: x[None], scenarios.rectangle(duration=0.3))
    with pytest.raises(ValueError, match="config.differentiation"):
        sensitivity.value_and_grad(scene, nmpc.NMPCConfig.paper(differentiation="forward"),
                                   ArmParams.paper(), jax.random.PRNGKey(0), wrt=("Q", "R"),
                                   mode="reverse")
