"""Short closed-loop runs: a detour around a sphere on the path, and vmap over scenarios."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import closed_loop as cl
from jaxnmpc import nmpc
from jaxnmpc import predictor as pr
from jaxnmpc.geometry import Box
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

P = ArmParams.paper()
Q0 = (0.0, 0.7, -1.6, 0.6)
START = np.asarray(forward_kinematics(P, jnp.asarray(Q0)))
VELOCITY = np.array([0.0, 0.03, 0.0])  # 3 cm/s sideways
CONFIG = nmpc.NMPCConfig.paper(R=0.05, clearance_constraint=1.0, d_safe=0.02)
PCFG = pr.PredictorConfig(window=20)


def scene(offset=0.0):
    """A straight 30 cm line from the tip's start, with a static 5 cm sphere on it at t = 5 s."""
    centre = START + 5.0 * VELOCITY + np.array([0.0, 0.0, offset])
    return Scenario.from_functions(
        q0=Q0, duration=10.0, desired=lambda t: jnp.asarray(START) + t * jnp.asarray(VELOCITY),
        spheres=[(lambda t: jnp.asarray(centre) + 0.0 * t, 0.05)],
        boxes=[Box(np.array([-0.6, -0.6, -0.6]), np.full(3, 0.05))])


@pytest.fixture(scope="module")
def sim():
    return jax.jit(lambda s, key: cl.simulate(s, CONFIG, P, key, predictor_config=PCFG))


def test_sphere_on_the_path_makes_the_arm_detour(sim):
    with_sphere = scene()
    without = with_sphere.replace(sphere_mask=jnp.zeros(1, bool))
    key = jax.random.PRNGKey(0)
    a, b = sim(with_sphere, key), sim(without, key)
    for tr in (a, b):
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tr)
                   if jnp.issubdtype(x.dtype, jnp.floating))
        assert float(jnp.max(jnp.abs(tr.V))) <= 24.0 + 1e-9
        assert not bool(jnp.any(tr.fallback))
    # without the sphere the tip follows the line, straight through where the sphere would be
    assert float(jnp.max(b.dp[2:])) < 0.01
    through = jnp.min(jnp.linalg.norm(b.tip - jnp.asarray(with_sphere.sphere_centers[0, :]),
                                      axis=1))
    assert float(through) < 0.05
    # with it the arm keeps clear, leaving the line by more than the sphere's radius
    assert float(jnp.min(a.clearance)) > 0.0
    assert float(jnp.max(a.dp)) > 0.05


def test_vmap_over_scenarios_equals_single_runs(sim):
    # Offsets off the line: a sphere exactly on it is a bifurcation (pass left or right), where
    # batched and single runs may round differently and then rightly choose different sides.
    scenes = [scene(offset) for offset in (0.15, -0.15, 0.25, 0.3)]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
    key = jax.random.PRNGKey(1)
    batched = jax.jit(jax.vmap(lambda s: cl.simulate(s, CONFIG, P, key, predictor_config=PCFG)))(
        batch)
    for i, s in enumerate(scenes):
        single = sim(s, key)
        np.testing.assert_allclose(batched.q[i], single.q, atol=1e-6)
        np.testing.assert_allclose(batched.clearance[i], single.clearance, atol=1e-6)
