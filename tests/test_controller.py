"""controller: input checks and the handling of missing measurements, stage by stage (the whole
step against the built-in plant's loop is in test_mujoco_plant.py and test_closed_loop.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import controller, nmpc, predictor, scenarios
from jaxnmpc.geometry import Obstacles, Sphere
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams

P = ArmParams.paper()
CONFIG = nmpc.NMPCConfig.soft_only()
PCFG = predictor.PredictorConfig(window=5, kind="cv")  # constant velocity: exact predictions
SCENE = scenarios.moving_target(duration=2.0)
WORLD = controller.World.from_scenario(SCENE)
X = jnp.concatenate([SCENE.q0, SCENE.qd0])


def fresh(spheres=1, boxes=1):  # SCENE has one box
    return controller.init(CONFIG, P, PCFG, spheres=spheres, boxes=boxes,
                           key=jax.random.PRNGKey(0))


def test_init_shapes():
    s = fresh(3)
    assert s.spheres.history.shape == (3, 3, 3) and s.target.history.shape == (3, 3)
    assert s.solve.U.shape == (CONFIG.Nc, 4) and not bool(s.solve.fallback)
    with pytest.raises(ValueError, match="spheres"):
        controller.init(CONFIG, P, spheres=-1, key=jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="boxes"):
        controller.init(CONFIG, P, spheres=1, boxes=-1, key=jax.random.PRNGKey(0))
    # a state built for no box, stepped in a world of one: the solve's rows would not match
    with pytest.raises(ValueError, match=r"World\.obstacles\.box_mask"):
        controller.step(fresh(boxes=0), X, controller.Measurements(spheres=jnp.zeros((1, 3))),
                        WORLD, desired=jnp.zeros((CONFIG.Np, 3)))


def test_bad_inputs_name_the_field():
    s = fresh()
    good = controller.Measurements(spheres=jnp.zeros((1, 3)), target=jnp.zeros(3))
    with pytest.raises(ValueError, match="Measurements.spheres"):
        controller.step(s, X, good._replace(spheres=jnp.zeros(3)), WORLD)
    with pytest.raises(ValueError, match="Measurements.target"):
        controller.step(s, X, good._replace(target=None), WORLD)
    with pytest.raises(ValueError, match="desired"):
        controller.step(s, X, good, WORLD, desired=jnp.zeros((CONFIG.Np + 1, 3)))
    with pytest.raises(ValueError, match="x: expected shape"):
        controller.step(s, X[:4], good, WORLD)
    with pytest.raises(ValueError, match=r"World\.obstacles\.spheres\.radius"):
        controller.step(s, X, good, controller.World(WORLD.obstacles.moved(
            WORLD.obstacles.spheres.center, jnp.ones(2))))
    path = jnp.zeros((CONFIG.Np, 3))
    with pytest.raises(ValueError, match="desired: required with track"):
        controller.step(s, X, good, WORLD, track=jnp.array(True))
    with pytest.raises(ValueError, match=r"track: expected shape \(\)"):
        controller.step(s, X, good, WORLD, desired=path, track=jnp.ones(2, bool))
    with pytest.raises(ValueError, match="Measurements.target"):
        controller.step(s, X, good._replace(target=None), WORLD, desired=path,
                        track=jnp.array(False))


def test_never_seen_sphere_is_left_out_and_never_seen_target_holds_the_tip():
    nan = jnp.full(3, jnp.nan)
    s = controller.perceive(fresh(), controller.Measurements(nan[None], nan), tracked=True)
    paths, target_path, obs = controller.horizon_obstacles(s, X, WORLD, None)
    assert not bool(obs.sphere_mask[0]) and int(s.spheres.skipped[0]) == 1
    np.testing.assert_allclose(target_path, jnp.broadcast_to(forward_kinematics(P, X[:4]),
                                                             (CONFIG.Np, 3)), rtol=0, atol=0)
    assert obs.spheres.center.shape == (CONFIG.Np, 1, 3)
    assert bool(jnp.all(jnp.isfinite(paths))) and bool(jnp.all(jnp.isfinite(target_path)))

    # once seen (one sample: the constant-velocity predictor holds it still), it is in
    c, t = SCENE.obstacles.spheres.center[0], SCENE.desired[0]
    s = controller.perceive(s, controller.Measurements(c, t), tracked=True)
    paths, target_path, obs = controller.horizon_obstacles(s, X, WORLD, None)
    assert bool(obs.sphere_mask[0])
    np.testing.assert_allclose(obs.spheres.center[:, 0], jnp.broadcast_to(c[0], (CONFIG.Np, 3)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(target_path, jnp.broadcast_to(t, (CONFIG.Np, 3)), rtol=0,
                               atol=1e-12)
    # seen, then missing: predicted from its history, still in the problem
    s = controller.perceive(s, controller.Measurements(nan[None], nan), tracked=True)
    _, _, obs = controller.horizon_obstacles(s, X, WORLD, None)
    assert bool(obs.sphere_mask[0]) and int(s.spheres.skipped[0]) == 2


def test_path_mode_tracks_the_given_path_and_leaves_the_target_predictor_alone():
    s = fresh()
    z = controller.Measurements(SCENE.obstacles.spheres.center[0], SCENE.desired[0])
    s2 = controller.perceive(s, z, tracked=False)
    desired = SCENE.desired[1: 1 + CONFIG.Np]
    _, target_path, _ = controller.horizon_obstacles(s2, X, WORLD, desired)
    assert target_path is desired
    for a, b in zip(jax.tree.leaves(s.target), jax.tree.leaves(s2.target), strict=True):
        assert a is b
    assert int(s2.spheres.samples[0]) == 1


def test_prediction_margin_grows_each_sphere_by_its_capped_error():
    """Sphere s at horizon step j is grown by min(e_j, cap) of its own predictor, so the smooth
    clearance of the solve drops by exactly that (one sphere, no box: the soft-min shifts).
    (The forecast's margin alone: `reach_steps` = 0; the near steps' reach in the next test.)"""
    s = fresh(2)
    assert s.spheres.error.shape == (2, CONFIG.Np)  # init raised error_horizon to N_p
    first = SCENE.obstacles.spheres.center[0, 0]
    c = jnp.stack([first, first + 0.4])
    s = controller.perceive(s, controller.Measurements(c, SCENE.desired[0]), tracked=False)
    e = jnp.array([[0.001, 0.002, 0.01, 0.03, 0.2], [0.0, 0.1, 0.0, 0.0, 0.004]])
    s = s._replace(spheres=s.spheres._replace(error=e))
    # two spheres, and the state's one box slot left empty
    world = controller.World(Obstacles.create([Sphere(np.zeros(3), 0.1),
                                               Sphere(np.zeros(3), 0.05)], max_boxes=1))
    desired = jnp.zeros((CONFIG.Np, 3))
    cap = 0.05
    on = s._replace(config=CONFIG.replace(prediction_margin=jnp.asarray(1.0),
                                          margin_cap=jnp.asarray(cap), reach_steps=0.0))
    _, _, plain = controller.horizon_obstacles(s, X, world, desired)
    _, _, grown = controller.horizon_obstacles(on, X, world, desired)
    radius = world.obstacles.spheres.radius
    np.testing.assert_array_equal(plain.spheres.radius, jnp.broadcast_to(radius, (CONFIG.Np, 2)))
    np.testing.assert_allclose(grown.spheres.radius,
                               radius[None, :] + np.minimum(e, cap).T, rtol=1e-15)
    one = lambda o: o.replace(sphere_mask=jnp.array([True, False]))  # noqa: E731
    U = jnp.full((CONFIG.Nc, 4), 3.0)
    do = [nmpc.predict(CONFIG, P, U, X, desired, one(o)).do for o in (plain, grown)]
    np.testing.assert_allclose(do[0] - do[1], np.minimum(e[0], cap), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="error_horizon"):
        controller.horizon_obstacles(s._replace(config=CONFIG.replace(Np=6)), X, world, None)


def test_an_unseen_sphere_and_every_sphere_s_near_steps_are_held_and_grown_by_their_reach():
    """With the margin on, a sphere unseen for g samples is where it was last measured, grown
    at step j by (g + j) times the largest step it was measured at (uncapped); a seen one is
    held there too over its first `reach_steps` steps, grown by j times its own largest step,
    and keeps its forecast and capped margin beyond; with the margin off nothing changes."""
    s = fresh(2)
    first = SCENE.obstacles.spheres.center[0, 0]
    step = jnp.array([0.01, -0.02, 0.0])  # per sample; the second sphere moves at half of it
    for k in range(4):
        seen = jnp.stack([first + k * step, first + 0.4 + 0.5 * k * step])
        s = controller.perceive(s, controller.Measurements(seen, SCENE.desired[0]), tracked=False)
    for _ in range(2):  # the first sphere unseen twice
        gone = jnp.stack([jnp.full(3, jnp.nan), first + 0.4 + 2.0 * step])
        s = controller.perceive(s, controller.Measurements(gone, SCENE.desired[0]),
                                tracked=False)
    last = jnp.stack([first + 3 * step, first + 0.4 + 2.0 * step])
    assert s.spheres.unseen.tolist() == [2, 0]
    world = controller.World(Obstacles.create([Sphere(np.zeros(3), 0.1),
                                               Sphere(np.zeros(3), 0.05)], max_boxes=1))
    desired = jnp.zeros((CONFIG.Np, 3))
    lead = np.arange(1, CONFIG.Np + 1)
    size = float(jnp.linalg.norm(step))
    paths, _, plain = controller.horizon_obstacles(s, X, world, desired)
    np.testing.assert_array_equal(plain.spheres.center, jnp.swapaxes(paths, 0, 1))
    for near in (2, 0, 5):
        on = s._replace(config=CONFIG.replace(prediction_margin=jnp.asarray(1.0),
                                              margin_cap=jnp.asarray(0.05), reach_steps=near))
        _, _, grown = controller.horizon_obstacles(on, X, world, desired)
        np.testing.assert_allclose(grown.spheres.center[:, 0],
                                   jnp.broadcast_to(last[0], (5, 3)), atol=1e-15)
        np.testing.assert_allclose(grown.spheres.radius[:, 0], 0.1 + (2 + lead) * size,
                                   rtol=1e-12)
        held = lead <= near
        np.testing.assert_allclose(grown.spheres.center[held, 1],
                                   jnp.broadcast_to(last[1], (int(held.sum()), 3)), atol=1e-15)
        np.testing.assert_allclose(grown.spheres.radius[held, 1], 0.05 + lead[held] * size / 2,
                                   rtol=1e-12)
        np.testing.assert_array_equal(grown.spheres.center[~held, 1],
                                      plain.spheres.center[~held, 1])
        np.testing.assert_allclose(grown.spheres.radius[~held, 1],
                                   0.05 + np.minimum(s.spheres.error[1], 0.05)[~held],
                                   rtol=1e-15)


def test_a_sphere_seen_once_is_grown_at_the_prior_speed():
    """One measurement measures no speed: with the margin on, a sphere seen once and then
    unseen for g samples is held there and grown at step j by (g + j) obstacle_speed T."""
    s = fresh(1)
    first = SCENE.obstacles.spheres.center[0, :1]
    s = controller.perceive(s, controller.Measurements(first, SCENE.desired[0]), tracked=False)
    for _ in range(2):
        s = controller.perceive(s, controller.Measurements(jnp.full((1, 3), jnp.nan),
                                                           SCENE.desired[0]), tracked=False)
    world = controller.World(Obstacles.create([Sphere(np.zeros(3), 0.1)], max_boxes=1))
    config = CONFIG.replace(prediction_margin=1.0, obstacle_speed=0.2)
    _, _, grown = controller.horizon_obstacles(s._replace(config=config), X, world,
                                               jnp.zeros((CONFIG.Np, 3)))
    np.testing.assert_allclose(grown.spheres.center[:, 0], jnp.broadcast_to(first[0], (5, 3)),
                               atol=1e-15)
    lead = np.arange(1, CONFIG.Np + 1)
    np.testing.assert_allclose(grown.spheres.radius[:, 0], 0.1 + (2 + lead) * 0.2 * CONFIG.T,
                               rtol=1e-12)
