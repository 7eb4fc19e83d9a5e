import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import geometry, kinematics


def eq1(l, q):
    q1, q2, q3, q4 = q
    c2, c23, c234 = np.cos(q2), np.cos(q2 + q3), np.cos(q2 + q3 + q4)
    s2, s23, s234 = np.sin(q2), np.sin(q2 + q3), np.sin(q2 + q3 + q4)
    rho = l[3] * c234 + l[2] * c23 + l[1] * c2
    return np.array([np.cos(q1) * rho, np.sin(q1) * rho, l[3] * s234 + l[2] * s23 + l[1] * s2])


def test_tip_is_eq1(paper_params):
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (20, 4)):
        np.testing.assert_allclose(kinematics.forward_kinematics(paper_params, jnp.asarray(q)),
                                   eq1(np.asarray(paper_params.lengths), q), atol=1e-12)


def test_joint_positions_shape_and_link_lengths(paper_params):
    q = jnp.array([0.3, -0.2, 0.5, 1.1])
    p = kinematics.joint_positions(paper_params, q)
    assert p.shape == (4, 3)
    np.testing.assert_allclose(p[0], 0.0)
    np.testing.assert_allclose(jnp.linalg.norm(jnp.diff(p, axis=0), axis=1),
                               paper_params.lengths[1:], atol=1e-12)
    a, b = kinematics.link_segments(paper_params, q)
    np.testing.assert_allclose(a[0], [0, 0, -1.0])
    np.testing.assert_allclose(b[0], 0.0)


def test_jacobian_against_finite_differences(paper_params):
    q = jnp.array([0.4, 0.3, -0.7, 0.2])
    eps = 1e-6
    fd = np.stack([(kinematics.forward_kinematics(paper_params, q + eps * e)
                     - kinematics.forward_kinematics(paper_params, q - eps * e)) / (2 * eps)
                   for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(kinematics.jacobian(paper_params, q), fd, atol=1e-8)


def test_closed_form_jacobian_is_autodiffs_and_so_is_its_derivative(paper_params):
    """The closed form against jax.jacfwd of eq. (1) at random poses, and its own derivative
    (the second derivatives a prediction's sensitivities carry) against jax.hessian of eq. (1)."""
    autodiff = jax.jacfwd(kinematics.forward_kinematics, argnums=1)
    for q in np.random.default_rng(3).uniform(-np.pi, np.pi, size=(8, 4)):
        q = jnp.asarray(q)
        np.testing.assert_allclose(kinematics.jacobian(paper_params, q), autodiff(paper_params, q),
                                   rtol=0, atol=1e-14)
        np.testing.assert_allclose(
            jax.jacfwd(kinematics.jacobian, argnums=1)(paper_params, q),
            jax.hessian(kinematics.forward_kinematics, argnums=1)(paper_params, q),
            rtol=0, atol=1e-14)


def test_manipulability_vanishes_when_stretched(paper_params):
    # Arm straight out: joints 2-4 all move the tip perpendicular to the arm, rank drops.
    assert float(kinematics.manipulability(paper_params, jnp.array([0.0, 0.0, 0.0, 0.0]))) < 1e-8
    assert float(kinematics.manipulability(paper_params, jnp.array([0.0, 0.3, 0.8, 0.6]))) > 1e-3


def test_reverse_mode_is_finite_at_a_singular_pose_and_a_zero_distance(paper_params):
    """A reverse pass spreads a NaN local derivative even from an output it does not use
    (0 * NaN): the manipulability at a stretched arm and the norm of an exactly zero error (a
    random scene's path starts at the tip) have zero derivatives there, not NaN."""
    stretched = jnp.zeros(4)
    g = jax.grad(lambda q: 0.0 * kinematics.manipulability(paper_params, q) + q[1])(stretched)
    assert bool(jnp.all(jnp.isfinite(g))) and float(g[1]) == 1.0
    tip = kinematics.forward_kinematics(paper_params, stretched)
    g = jax.grad(lambda q: geometry.safe_norm(kinematics.forward_kinematics(paper_params, q)
                                              - tip))(stretched)
    assert bool(jnp.all(g == 0.0))
    v = jnp.array([3.0, 4.0, 0.0])
    assert float(geometry.safe_norm(v)) == 5.0
    np.testing.assert_allclose(jax.grad(geometry.safe_norm)(v), v / 5.0)
    # what jnp.linalg.norm gives there, so the test would see a regression
    assert bool(jnp.any(jnp.isnan(jax.grad(jnp.linalg.norm)(jnp.zeros(3)))))


def test_vmap_matches_loop(paper_params):
    qs = jnp.asarray(np.random.default_rng(1).normal(size=(5, 4)))
    batched = jax.vmap(kinematics.joint_positions, (None, 0))(paper_params, qs)
    for q, p in zip(qs, batched, strict=True):
        np.testing.assert_allclose(kinematics.joint_positions(paper_params, q), p)
