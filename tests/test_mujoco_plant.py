"""MuJoCo as the plant: its model of the arm against `dynamics` (an independent implementation of
the same equations: MuJoCo's recursive algorithms on the generated MJCF), one period against
`discrete_step`, and a closed-loop run against the built-in plant's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from jaxnmpc import (  # noqa: E402
    closed_loop,  # noqa: E402
    compiler,
    dynamics,
    kinematics,
    metrics,
    mujoco_plant,  # noqa: E402
    nmpc,
    predictor,  # noqa: E402
    scenarios,
)
from jaxnmpc.params import ArmParams  # noqa: E402

P = ArmParams.paper()
# other parameters, Coulomb friction excepted (MuJoCo's frictionloss is not the tanh form)
OTHER = ArmParams.paper(lengths=[0.8, 0.6, 0.35, 0.25], masses=[2.0, 0.7, 0.3, 0.2],
                        gear=[0.02, 0.01, 0.05, 0.2], J_m=[0.1, 0.3, 0.2, 0.05],
                        viscous=[0.1, 0.02, 0.3, 0.0], K_E=[0.5, 0.7, 0.9, 0.6], g=9.0)


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-np.pi, np.pi, (n, 4)), rng.uniform(-2.0, 2.0, (n, 4)),
            rng.uniform(-24.0, 24.0, (n, 4)))


@pytest.mark.parametrize("params", [P, OTHER], ids=["paper", "other"])
def test_mass_matrix_bias_and_acceleration_equal_dynamics(params):
    """MuJoCo's M (mj_fullM) includes the armature J_m / r^2 on its diagonal: M - armature is
    `mass_matrix`, M itself `effective_inertia`. qfrc_bias is C qd + G; qacc is eq. (2)."""
    model, data = mujoco_plant.load(params)
    np.testing.assert_allclose(model.dof_armature, params.J_m / params.gear**2, rtol=1e-15)
    for q, qd, V in zip(*random_states(8), strict=True):
        mujoco_plant.set_state(data, np.concatenate([q, qd]))
        data.ctrl[:] = V
        mujoco.mj_forward(model, data)
        M = mujoco_plant.full_mass_matrix(model, data)
        qj, qdj = jnp.asarray(q), jnp.asarray(qd)
        np.testing.assert_allclose(M - np.diag(model.dof_armature),
                                   dynamics.mass_matrix(params, qj), rtol=0, atol=1e-8)
        np.testing.assert_allclose(M, dynamics.effective_inertia(params, qj), rtol=0, atol=1e-8)
        np.testing.assert_allclose(data.qfrc_bias, dynamics.bias_forces(params, qj, qdj),
                                   rtol=0, atol=1e-8)
        np.testing.assert_allclose(data.qacc, dynamics.joint_acceleration(
            params, qj, qdj, jnp.asarray(V)), rtol=1e-10, atol=1e-8)
        # the joint axes of eq. (1): MuJoCo's tip site is the project's forward kinematics
        np.testing.assert_allclose(data.site_xpos[0], kinematics.forward_kinematics(params, qj),
                                   rtol=0, atol=1e-12)


def test_one_period_under_constant_voltage_equals_discrete_step():
    model, data = mujoco_plant.load(P)
    step = compiler.jit(lambda x, V: dynamics.discrete_step(P, x, V, 0.5, substeps=64))
    n = int(round(0.5 / mujoco_plant.TIMESTEP))
    for q, qd, V in zip(*random_states(4, seed=1), strict=True):
        x = np.concatenate([q, 0.1 * qd])
        mujoco_plant.set_state(data, x)
        data.ctrl[:] = V
        mujoco.mj_step(model, data, nstep=n)
        np.testing.assert_allclose(mujoco_plant.get_state(data),
                                   step(jnp.asarray(x), jnp.asarray(V)), rtol=0, atol=1e-5)
        assert abs(data.time - 0.5) < 1e-12
        data.time = 0.0


def test_shipped_asset_is_the_generated_paper_arm():
    """assets/arm.xml is `mjcf(ArmParams.paper())`; regenerate it with
    `mujoco_plant.write_arm_asset()` after changing the generator."""
    assert mujoco_plant.ARM_ASSET.read_text() == mujoco_plant.mjcf(P)
    model = mujoco.MjModel.from_xml_path(str(mujoco_plant.ARM_ASSET))
    assert (model.nq, model.nv, model.nu, model.nmocap) == (4, 4, 4, 0)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert model.opt.timestep == 0.002
    np.testing.assert_allclose(model.actuator_ctrlrange, np.tile([-24.0, 24.0], (4, 1)))


def test_scene_obstacles_are_mocap_bodies():
    scene = scenarios.rectangle(duration=2.0)
    model, data = mujoco_plant.load(P, scene)
    assert model.nmocap == 2  # one sphere, one box
    mujoco_plant.move_obstacles(data, scene, 3)
    obstacles = scene.obstacles
    np.testing.assert_allclose(data.mocap_pos[0], obstacles.spheres.center[3, 0], rtol=0, atol=0)
    np.testing.assert_allclose(data.mocap_pos[1], obstacles.boxes.center[0], rtol=0, atol=1e-15)


def test_timestep_must_divide_the_period():
    with pytest.raises(ValueError, match="timestep"):
        mujoco_plant.simulate(scenarios.rectangle(duration=1.0), nmpc.NMPCConfig.soft_only(), P,
                              jax.random.PRNGKey(0), timestep=0.003)


DURATION = 20.0
CONFIG = nmpc.NMPCConfig.paper()
PCFG = predictor.PredictorConfig(window=20)


@pytest.fixture(scope="module")
def rectangle_runs():
    """20 s of the rectangle: MuJoCo integrating the arm, and the built-in plant integrated by
    the same method (RK4 at MuJoCo's 2 ms step, `plant_substeps` = 250)."""
    scene = scenarios.rectangle(duration=DURATION)
    key = jax.random.PRNGKey(0)
    n = int(round(scene.T / mujoco_plant.TIMESTEP))
    ref = compiler.jit(lambda s: closed_loop.simulate(s, CONFIG, P, key, predictor_config=PCFG,
                                                      plant_substeps=n))(scene)
    run = mujoco_plant.simulate(scene, CONFIG, P, key, predictor_config=PCFG)
    return scene, jax.tree.map(np.asarray, ref), run


def test_a_short_closed_loop_on_mujoco_runs():
    """The controller on the MuJoCo plant for 2 s of the rectangle: a Trace of the built-in
    loop's shapes, finite, never fallen back. (~55 s under load: the loop's jitted sample, the
    controller and the predictors, that the MuJoCo loop calls. The 20-s comparison with the
    built-in plant below compiles two closed loops, ~90 s: `-m slow`.)"""
    scene = scenarios.rectangle(duration=2.0)
    key = jax.random.PRNGKey(0)
    tr = mujoco_plant.simulate(scene, CONFIG, P, key, predictor_config=PCFG)
    want = jax.eval_shape(lambda s: closed_loop.simulate(s, CONFIG, P, key,
                                                         predictor_config=PCFG), scene)
    assert jax.tree.structure(tr) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(tr), jax.tree.leaves(want), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(tr)
               if np.issubdtype(x.dtype, np.floating))
    assert not bool(np.any(tr.fallback)) and float(np.min(tr.clearance)) > 0.0
    # the controller moved the arm: the tip left its start
    assert float(np.linalg.norm(tr.tip[-1] - tr.tip[0])) > 1e-3


@pytest.mark.slow
def test_rectangle_with_the_mujoco_plant_tracks_the_builtin_plant(rectangle_runs):
    """The same Trace, and a max tip difference under 2 mm over the run. (Against the default
    4-substep plant the plants differ by 5e-8 m, which the solve amplifies to centimetres at the
    sphere's passage: docs/controller.md.)"""
    _, ref, tr = rectangle_runs
    assert jax.tree.structure(tr) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(tr), jax.tree.leaves(ref), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(tr)
               if np.issubdtype(x.dtype, np.floating))
    diff = float(np.max(np.linalg.norm(tr.tip - ref.tip, axis=1)))
    assert diff < 2e-3, diff
    assert float(np.min(tr.clearance)) > 0.0 and not bool(np.any(tr.fallback))
    np.testing.assert_array_equal(tr.t, ref.t)
    np.testing.assert_array_equal(tr.desired, ref.desired)
    # the first sample sees the same state, so the first decision is the same
    np.testing.assert_allclose(tr.V[0], ref.V[0], rtol=0, atol=1e-12)


@pytest.mark.slow
def test_in_float64_the_loop_does_not_amplify_the_plants_difference():
    """The 30-s rectangle at the library's defaults, MuJoCo against the default built-in plant
    (4 RK4 substeps: the plants differ by 5e-8 m). In float32 the loop's way round the sphere
    is decided by round-off and the RMS is 30 or 61 mm (docs/controller.md, "The loop and
    round-off"); in float64 the loop is continuous and the two runs agree (measured: 2.4e-5 mm
    max tip difference). `-m slow`: two 30-s closed loops, ~90 s."""
    scene = scenarios.rectangle(duration=30.0)
    key = jax.random.PRNGKey(0)
    ref = jax.tree.map(np.asarray, compiler.jit(
        lambda s: closed_loop.simulate(s, CONFIG, P, key))(scene))
    run = mujoco_plant.simulate(scene, CONFIG, P, key)
    assert ref.tip.dtype == np.float64
    assert float(np.max(np.linalg.norm(run.tip - ref.tip, axis=1))) < 1e-6
    rms = [metrics.summary(t, CONFIG, "path", T=scene.T)["rms_tracking_error_m"]
           for t in (ref, run)]
    np.testing.assert_allclose(rms[1], rms[0], rtol=1e-4)


@pytest.mark.slow
def test_replaying_the_builtin_voltages_in_mujoco_gives_its_path(rectangle_runs):
    """Open loop, the plants alone: the built-in run's voltages, held over each period in
    MuJoCo, reproduce its states over all 40 periods."""
    _, ref, _ = rectangle_runs
    model, data = mujoco_plant.load(P)
    mujoco_plant.set_state(data, np.concatenate([ref.q[0], ref.qd[0]]))
    n = int(round(0.5 / mujoco_plant.TIMESTEP))
    for k in range(len(ref.t)):
        np.testing.assert_allclose(mujoco_plant.get_state(data),
                                   np.concatenate([ref.q[k], ref.qd[k]]), rtol=0, atol=1e-9)
        data.ctrl[:] = ref.V[k]
        mujoco.mj_step(model, data, nstep=n)
