import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnmpc import compiler, scenarios


def test_paper_motions_are_eqs_9_and_10():
    t = 37.3
    r1 = 0.1 * np.cos(0.06 * np.pi * t) + 0.5
    r2 = 0.2 * np.cos(0.01 * np.pi * t)
    np.testing.assert_allclose(scenarios.paper_obstacle(t), [r1 * np.cos(0.01 * np.pi * t),
                                                             r1 * np.sin(0.01 * np.pi * t),
                                                             -0.1 + r2 * np.sin(0.05 * np.pi * t)])
    r3 = 0.2 * np.cos(0.06 * np.pi * t) + 0.5
    np.testing.assert_allclose(scenarios.paper_target(t), [r3 * np.cos(0.01 * np.pi * t),
                                                           r3 * np.sin(0.01 * np.pi * t),
                                                           0.5 + 0.2 * np.cos(0.01 * np.pi * t)])


def test_rectangle_path_is_a_closed_rectangle_at_constant_speed():
    t = jnp.linspace(0.0, 60.0, 6001)
    pts = np.asarray(compiler.jit(jax.vmap(scenarios.rectangle_path))(t[::10]))
    np.testing.assert_allclose(pts[0], np.asarray(scenarios.rectangle_path(60.0)), atol=1e-9)
    speed = np.linalg.norm(np.diff(pts, axis=0), axis=1) / float(t[10] - t[0])
    perimeter = 2 * (scenarios.RECT_WIDTH + scenarios.RECT_HEIGHT)
    np.testing.assert_allclose(np.median(speed), perimeter / 60.0, rtol=1e-6)
    assert np.max(np.linalg.norm(pts, axis=1)) < scenarios.REACH


@pytest.mark.parametrize("make", [scenarios.rectangle, scenarios.moving_target])
def test_obstacles_stay_clear_of_the_column(make):
    """Link 1 does not count in D_o (docs/geometry.md): the scenes keep obstacles 10 cm away."""
    s = make()
    centres = np.asarray(s.obstacles.spheres.center)[:, 0]
    radial = np.linalg.norm(centres[:, :2], axis=1)
    assert np.min(radial - float(s.obstacles.spheres.radius[0])) - 0.05 >= 0.1
    box = s.obstacles.boxes
    box_c, box_h = np.asarray(box.center[0]), np.asarray(box.half_extents[0])
    assert np.linalg.norm(box_c[:2]) - np.linalg.norm(box_h[:2]) - 0.05 >= 0.1


def test_shapes_and_static_fields():
    s = scenarios.rectangle(duration=10.0)
    assert s.steps == 20 and s.mode == "path"
    assert s.desired.shape == (21 + scenarios.LOOKAHEAD, 3)
    assert s.obstacles.spheres.center.shape == (21 + scenarios.LOOKAHEAD, 1, 3)
    # the period is static: kept by a change of dtype, and no leaf of a batch of scenes
    assert jax.tree.map(lambda x: x.astype(jnp.float32), s).T == s.T == 0.5
    with pytest.raises(ValueError, match=r"Scenario\.T: .*cannot be traced"):
        jax.jit(lambda T: s.replace(T=T).q0)(0.5)


def test_path_out_of_reach_warns_with_the_time():
    with pytest.warns(UserWarning, match=r"reach .* t = 4\.5 s"):
        scenarios.Scenario.from_functions(q0=(0.0, 0.0, 0.0, 0.0), duration=5.0,
                                          desired=lambda t: jnp.array([0.28 * t, 0.0, 0.0]))


@pytest.mark.parametrize("kwargs,field", [(dict(q0=(0.0, 0.0, 0.0)), "q0"),
                                          (dict(mode="orbit"), "mode"),
                                          (dict(T=-0.5), "T"),
                                          (dict(q0=(0.0, float("nan"), 0.0, 0.0)), "q0")])
def test_bad_scenario_names_the_field(kwargs, field):
    args = dict(q0=(0.0, 0.3, 0.2, 0.1), duration=5.0, desired=lambda t: jnp.array([0.5, 0, 0.2]),
                spheres=[(scenarios.paper_obstacle, 0.1)])
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        scenarios.Scenario.from_functions(**args)
