import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from jaxnmpc import compiler, geometry
from jaxnmpc.kinematics import joint_positions

SETTINGS = settings(max_examples=40, deadline=None)
coord = st.floats(-1.0, 1.0, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)
angle = st.floats(-np.pi, np.pi, allow_nan=False)

# jax.jit where a test transforms the function (compiler.jit's options are for top-level programs)
seg_point = jax.jit(geometry.segment_point_distance)
seg_box = jax.jit(geometry.segment_box_distance)
box_sdf = compiler.jit(geometry.box_signed_distance)
# jitted: eagerly, every call of the loop-free box distance dispatches its ~50 candidates op by op
link_distances = compiler.jit(geometry.link_distances)
clearance = compiler.jit(geometry.clearance)
soft_clearance = jax.jit(geometry.soft_clearance)


def rotation(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


boxes = st.builds(
    lambda c, h, ax, ay, az: geometry.Box(c, 0.05 + np.abs(h) * 0.3, rotation(ax, ay, az)),
    vec3, vec3, angle, angle, angle)

S = np.linspace(0.0, 1.0, 200_001)[:, None]


def np_box_sdf(box, pts):
    local = (pts - np.asarray(box.center)) @ np.asarray(box.rotation)
    excess = np.abs(local) - np.asarray(box.half_extents)
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=-1)
    return outside + np.minimum(excess.max(axis=-1), 0.0)


@SETTINGS
@given(vec3, vec3, vec3)
def test_segment_point_against_dense_sampling(a, b, p):
    brute = np.min(np.linalg.norm(a + S * (b - a) - p, axis=1))
    assert abs(float(seg_point(a, b, p)) - brute) < 1e-5
    assert abs(float(seg_point(b, a, p)) - brute) < 1e-5  # symmetric in the ends


@SETTINGS
@given(vec3, vec3, boxes)
def test_segment_box_against_dense_sampling(a, b, box):
    brute = np.min(np_box_sdf(box, a + S * (b - a)))
    assert abs(float(seg_box(a, b, box)) - brute) < 1e-5
    assert abs(float(seg_box(b, a, box)) - brute) < 1e-5


GOLDEN = 0.6180339887498949


def golden_section_box_distance(a, b, box, iterations=60):
    """An independent reference: golden-section search of the convex signed distance along the
    segment (a bracket of 0.618^60 of its length), plus both ends."""

    def f(s):
        return geometry.box_signed_distance(box, a + s * (b - a))

    def step(_, state):
        lo, hi, x1, x2, f1, f2 = state
        left = f1 < f2
        lo, hi = jnp.where(left, lo, x1), jnp.where(left, x2, hi)
        xn = jnp.where(left, hi - GOLDEN * (hi - lo), lo + GOLDEN * (hi - lo))
        fn = f(xn)
        return (lo, hi, jnp.where(left, xn, x2), jnp.where(left, x1, xn),
                jnp.where(left, fn, f2), jnp.where(left, f1, fn))

    z = jnp.zeros(())
    lo, hi, *_ = jax.lax.fori_loop(0, iterations, step,
                                   (z, z + 1, 1 - GOLDEN + z, GOLDEN + z, f(1 - GOLDEN), f(GOLDEN)))
    return jnp.minimum(f(0.5 * (lo + hi)), jnp.minimum(f(0.0), f(1.0)))


# compiled once for both tests below (the same shapes: B pairs)
golden = compiler.jit(jax.vmap(golden_section_box_distance))
loop_free = compiler.jit(jax.vmap(geometry.segment_box_distance))
B = 4000


def test_loop_free_box_distance_equals_golden_section():
    """The closed-form candidates against a 60-step golden-section search on 4,000 random
    segment-box pairs: long, short, axis-parallel and penetrating ones."""
    r = np.random.default_rng(0)
    a = r.uniform(-1, 1, (B, 3))
    b = r.uniform(-1, 1, (B, 3))
    b[:500] = a[:500] + r.uniform(-0.05, 0.05, (500, 3))  # short
    b[500:1000, 1:] = a[500:1000, 1:]  # parallel to the x axis
    rot = np.stack([rotation(*r.uniform(-np.pi, np.pi, 3)) for _ in range(B)])
    rot[:1000] = np.eye(3)
    box = geometry.Box.stacked(jnp.asarray(r.uniform(-0.5, 0.5, (B, 3))),
                               jnp.asarray(0.05 + r.uniform(0, 0.3, (B, 3))), jnp.asarray(rot))
    ours, ref = loop_free(a, b, box), golden(a, b, box)
    assert float(jnp.mean(ours < 0)) > 0.03  # penetrating pairs are covered
    np.testing.assert_allclose(ours, ref, atol=1e-9)


# link 4 of random scene 5 (`random_scenes(1, 8, 20.0)`) at step 24, a trial point of the
# float32 closed loop: its minimum is a kink (the segment enters the slab |z| <= h there) along
# which it runs within 3e-5 rad of parallel to the one face it is outside of
KINK_A = np.array([-0.81427962, 0.00053647842, -0.38318768])
KINK_B = np.array([-0.80190271, 0.00052832405, -0.083443075])
KINK_BOX = (np.array([-0.8262457, 0.16615763, -0.25090694]), np.full(3, 0.05))


def test_float32_box_distance_at_kinks_and_near_parallel_segments():
    """float32 against the float64 golden-section reference on random segments and axis-aligned
    boxes, 500 of them within 1e-5 of parallel to a face, and the captured kink, to float32's
    resolution; and the captured pair's clearance Hessian differentiable (reverse over forward
    over forward, what the unrolled closed-loop gradient takes). Before the refinement was
    confined to smooth minima, the kink read 4256 m (0.116 m is right) and that derivative was
    NaN."""
    r = np.random.default_rng(1)
    a = r.uniform(-0.5, 0.5, (B, 3))
    b = r.uniform(-0.5, 0.5, (B, 3))
    b[:500, 1] = a[:500, 1] + r.uniform(-1e-5, 1e-5, 500)  # almost parallel to the y faces
    a[-1], b[-1] = KINK_A, KINK_B
    center = r.uniform(-0.3, 0.3, (B, 3))
    half = 0.05 + r.uniform(0, 0.2, (B, 3))
    center[-1], half[-1] = KINK_BOX
    box = geometry.Box.stacked(jnp.asarray(center), jnp.asarray(half),
                               jnp.broadcast_to(jnp.eye(3), (B, 3, 3)))
    as32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    ours = loop_free(as32(a), as32(b), jax.tree.map(as32, box))
    ref = golden(a, b, box)
    np.testing.assert_allclose(ours, ref, atol=2e-6)
    one = jax.tree.map(lambda x: as32(x[-1]), box)
    hessian = jax.jacfwd(jax.jacfwd(lambda a: geometry.segment_box_distance(a, as32(KINK_B), one)))
    grad = compiler.jit(jax.grad(lambda a: jnp.sum(jnp.sin(hessian(a)))))(as32(KINK_A))
    assert np.all(np.isfinite(hessian(as32(KINK_A)))) and np.all(np.isfinite(grad))


@SETTINGS
@given(vec3, boxes)
def test_box_distance_against_sampled_surface(p, box):
    """Outside the box the signed distance is the distance to the nearest surface point."""
    if np_box_sdf(box, p[None])[0] <= 0:
        return
    g = np.linspace(-1, 1, 301)
    u, v = np.meshgrid(g, g)
    faces = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            pts = np.zeros((u.size, 3))
            others = [i for i in range(3) if i != axis]
            pts[:, axis] = side
            pts[:, others[0]], pts[:, others[1]] = u.ravel(), v.ravel()
            faces.append(pts)
    local = np.concatenate(faces) * np.asarray(box.half_extents)
    world = local @ np.asarray(box.rotation).T + np.asarray(box.center)
    brute = np.min(np.linalg.norm(world - p, axis=1))
    # surface sampled at spacing 2 h / 300: the nearest sample is within that of the true point
    spacing = 2 * float(np.max(box.half_extents)) / 300
    assert float(box_sdf(box, p)) <= brute + 1e-9
    assert brute - float(box_sdf(box, p)) < spacing


@SETTINGS
@given(vec3, vec3, boxes, angle, angle, angle, vec3)
def test_rigid_motion_invariance(a, b, box, ax, ay, az, shift):
    R = rotation(ax, ay, az)
    moved = geometry.Box(R @ np.asarray(box.center) + shift, box.half_extents,
                         R @ np.asarray(box.rotation))
    d0 = float(seg_box(a, b, box))
    d1 = float(seg_box(R @ a + shift, R @ b + shift, moved))
    assert abs(d0 - d1) < 1e-9
    p = np.asarray(box.center)
    assert abs(float(seg_point(a, b, p)) - float(seg_point(R @ a + shift, R @ b + shift,
                                                           R @ p + shift))) < 1e-9


def test_masked_slots_ignored(paper_params):
    q = jnp.array([0.0, 0.3, 0.4, -0.2])
    near = geometry.Sphere(jnp.array([0.5, 0.0, 0.3]), 0.05)
    one = geometry.Obstacles.create([near], [], max_spheres=3, max_boxes=2)
    d = link_distances(paper_params, q, one)
    assert d.shape == (3, 5)
    np.testing.assert_allclose(d[:, 1:], geometry.FAR)
    alone = geometry.Obstacles.create([near], [])
    np.testing.assert_allclose(clearance(paper_params, q, one),
                               clearance(paper_params, q, alone))


def test_clearance_hand_computed(paper_params):
    # Arm straight out along +x: links 2-4 cover x in [0, 1.2] on the x axis.
    q = jnp.zeros(4)
    sph = geometry.Sphere(jnp.array([0.7, 0.0, 0.5]), 0.1)  # above link 3 (radius 0.03)
    cube = geometry.Box(jnp.array([1.8, 0.0, 0.0]), jnp.array([0.1, 0.1, 0.1]))  # beyond the tip
    obs = geometry.Obstacles.create([sph], [cube])
    d = link_distances(paper_params, q, obs)
    np.testing.assert_allclose(d[:, 0], [np.hypot(0.2, 0.5) - 0.04 - 0.1, 0.5 - 0.03 - 0.1,
                                         np.hypot(0.2, 0.5) - 0.025 - 0.1], atol=1e-9)
    np.testing.assert_allclose(d[2, 1], 1.8 - 0.1 - 1.2 - 0.025, atol=1e-9)
    np.testing.assert_allclose(clearance(paper_params, q, obs), 0.5 - 0.13, atol=1e-9)
    # Elbow up 90 degrees: link 2 vertical, the tip at (0.7, 0, 0.5): inside the sphere.
    q = jnp.array([0.0, np.pi / 2, -np.pi / 2, 0.0])
    tip = joint_positions(paper_params, q)[-1]
    np.testing.assert_allclose(tip, [0.7, 0.0, 0.5], atol=1e-12)
    assert float(clearance(paper_params, q, obs)) < 0


def test_soft_clearance_bounds(paper_params):
    q = jnp.array([0.2, 0.3, 0.4, -0.2])
    obs = geometry.Obstacles.create(
        [geometry.Sphere(jnp.array([0.5, 0.2, 0.3]), 0.05)],
        [geometry.Box(jnp.array([0.3, -0.4, 0.0]), jnp.array([0.1, 0.1, 0.1]))], max_spheres=2)
    hard = float(clearance(paper_params, q, obs))
    for tau in (0.001, 0.01, 0.05):
        soft = float(soft_clearance(paper_params, q, obs, tau))
        assert soft <= hard + 1e-12
        assert hard - soft <= tau * np.log(3 * 2) + 1e-12  # 3 links x 2 live obstacles


def test_check_grads_nondegenerate():
    a, b = jnp.array([0.1, -0.2, 0.3]), jnp.array([0.6, 0.4, -0.1])
    p = jnp.array([0.5, 0.5, 0.5])
    box = geometry.Box(jnp.array([0.4, 0.6, 0.2]), jnp.array([0.1, 0.2, 0.15]),
                       jnp.asarray(rotation(0.3, -0.2, 0.5)))
    check_grads(seg_point, (a, b, p), order=1, modes=["rev", "fwd"])
    check_grads(lambda a, b, c: seg_box(a, b, geometry.Box(c, box.half_extents, box.rotation)),
                (a, b, box.center), order=1, modes=["rev"], atol=1e-5, rtol=1e-5)


DEGENERATE = {
    "zero-length segment": (jnp.array([0.1, 0.2, 0.3]), jnp.array([0.1, 0.2, 0.3]),
                            jnp.array([0.5, 0.0, 0.0])),
    "point on the segment": (jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), jnp.array([0.5, 0.0, 0.0])),
    "coincident points": (jnp.zeros(3), jnp.zeros(3), jnp.zeros(3)),
    "point at an end": (jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]), jnp.zeros(3)),
}


@pytest.mark.parametrize("case", sorted(DEGENERATE))
def test_gradients_finite_at_degenerate_point_cases(case):
    a, b, p = DEGENERATE[case]
    grads = jax.grad(lambda a, b, p: geometry.capsule_sphere_distance(a, b, 0.03, p, 0.1),
                     argnums=(0, 1, 2))(a, b, p)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_gradients_finite_segment_inside_box_and_sphere_on_axis(paper_params):
    box = geometry.Box(jnp.zeros(3), jnp.array([0.5, 0.5, 0.5]))
    inside = compiler.jit(jax.grad(lambda a, b: geometry.capsule_box_distance(a, b, 0.03, box),
                                   argnums=(0, 1)))(
        jnp.array([-0.1, 0.0, 0.0]), jnp.array([0.1, 0.0, 0.0]))
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in inside)
    inner = seg_box(jnp.array([-0.1, 0.0, 0.0]), jnp.array([0.1, 0.0, 0.0]), box)
    assert float(inner) == pytest.approx(-0.5)
    # sphere centre on a link axis, and a whole clearance gradient through the arm
    q = jnp.zeros(4)
    obs = geometry.Obstacles.create(
        [geometry.Sphere(jnp.array([0.3, 0.0, 0.0]), 0.1)],
        [geometry.Box(jnp.array([0.6, 0.0, 0.0]), jnp.array([0.1, 0.1, 0.1]))])
    for f in (geometry.clearance, lambda p, q, o: soft_clearance(p, q, o, 0.01)):
        g = compiler.jit(jax.grad(f, argnums=(0, 1)))(paper_params, q, obs)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))


def test_bad_obstacles_name_the_field():
    with pytest.raises(ValueError, match="Sphere.radius"):
        geometry.Sphere(jnp.zeros(3), -0.1)
    with pytest.raises(ValueError, match="Box.half_extents"):
        geometry.Box(jnp.zeros(3), jnp.array([0.1, 0.0, 0.1]))
    with pytest.raises(ValueError, match="Box.rotation"):
        geometry.Box(jnp.zeros(3), jnp.ones(3), 2 * jnp.eye(3))
    with pytest.raises(ValueError, match="Sphere.center"):
        geometry.Sphere(jnp.array([0.0, float("nan"), 0.0]), 0.1)
