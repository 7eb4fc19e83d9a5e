"""Collision geometry: the arm as capsules, obstacles as spheres and boxes, clearance D_o.

Every pair function is written for one instance and vmapped by its callers; every one has finite
gradients everywhere (double-`where` norms), including zero-length segments, points on a segment
and segments inside a box. The arm's clearance counts links 2-4: link 1 is the fixed column below
the shoulder, which joint 1 only spins about its own axis, so no control can change its distance
to anything and a constraint on it could only be infeasible (docs/geometry.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc._pytree import leaf, pytree_dataclass
from jaxnmpc._validate import as_array, check, concrete
from jaxnmpc.kinematics import link_segments
from jaxnmpc.params import ArmParams

__all__ = ["Box", "box_signed_distance", "capsule_box_distance", "capsule_sphere_distance",
           "clearance", "FAR", "link_distances", "MOVING_LINKS", "NEWTON_MAX_STEP",
           "NEWTON_MIN_CURVATURE_ULPS", "Obstacles", "safe_norm", "segment_box_distance",
           "segment_point_distance", "soft_clearance", "soft_min", "Sphere"]

# Distance given to an empty (masked) obstacle slot: far beyond any workspace distance, finite so
# that soft-min and gradients stay finite.
FAR = 1e3
MOVING_LINKS = 3  # links 2-4, the rows of `link_distances`
# The box distance's Newton refinement (`_newton_refined`) applies at a smooth stationary point
# only: where its step in the segment's parameter s is at most this (a rounding-sized step:
# at a kink it is the slope over the curvature, of order one) ...
NEWTON_MAX_STEP = 1e-3
# ... and where the curvature along the segment is above this many ulps of its squared length
# (below, the segment runs parallel to the faces it is outside of, to within ~0.01 rad in
# float32 and ~5e-7 rad in float64)
NEWTON_MIN_CURVATURE_ULPS = 1e3


@pytree_dataclass
class Sphere:
    """center: (3,) [m]; radius: () [m] > 0. Batched as (n, 3), (n,) inside `Obstacles`."""

    center: jax.Array = leaf(shape=(3,))
    radius: jax.Array = leaf(shape=(), positive=True)

    @classmethod
    def stacked(cls, center, radius) -> Sphere:
        """Spheres with leading axes, center (..., 3) and radius (...), as `Obstacles` and the
        horizon hold them. Not validated: the fields may be traced."""
        return cls.__new__(cls).replace_stacked(center=center, radius=radius)


@pytree_dataclass
class Box:
    """center: (3,) [m]; half_extents: (3,) [m] > 0; rotation: (3, 3) box-to-world, default I."""

    center: jax.Array = leaf(shape=(3,))
    half_extents: jax.Array = leaf(shape=(3,), positive=True)
    rotation: jax.Array = leaf(None)  # None: the identity

    def __post_init__(self):
        if self.rotation is None:
            object.__setattr__(self, "rotation", as_array(np.eye(3)))
        else:
            object.__setattr__(self, "rotation", as_array(self.rotation))
        check("Box.rotation", self.rotation, shape=(3, 3))
        r = concrete(self.rotation)
        if r is not None and (not np.allclose(r.T @ r, np.eye(3), atol=1e-5)
                              or np.linalg.det(r) < 0):
            raise ValueError("Box.rotation: must be a proper rotation matrix (R^T R = I, det 1)")

    @classmethod
    def stacked(cls, center, half_extents, rotation) -> Box:
        """Boxes with leading axes, center and half_extents (..., 3), rotation (..., 3, 3).
        Not validated: the fields may be traced."""
        return cls.__new__(cls).replace_stacked(center=center, half_extents=half_extents,
                                                rotation=rotation)


@pytree_dataclass
class Obstacles:
    """A fixed number of sphere and box slots with masks, so scenes with different counts vmap.
    The one layout of the scene's obstacles: a `Scenario` holds one over time, the
    controller's `World` one (its sphere centres are the measurements'), and a solve one over
    its horizon.

    Attributes:
      spheres: Sphere with center (S, 3), radius (S,); over time (a scene's samples or a
        horizon) center (L, S, 3) and radius (S,) or (L, S).
      sphere_mask: (S,) bool, True for a live slot.
      boxes: Box with center (K, 3), half_extents (K, 3), rotation (K, 3, 3) (static boxes).
      box_mask: (K,) bool.
    """

    spheres: Sphere
    sphere_mask: jax.Array
    boxes: Box
    box_mask: jax.Array

    @classmethod
    def create(cls, spheres=(), boxes=(), max_spheres: int | None = None,
               max_boxes: int | None = None) -> Obstacles:
        """Pack lists of Sphere and Box into padded slots (zero slots of a kind allowed)."""
        S = len(spheres) if max_spheres is None else max_spheres
        K = len(boxes) if max_boxes is None else max_boxes
        if len(spheres) > S or len(boxes) > K:
            raise ValueError(f"Obstacles: {len(spheres)} spheres / {len(boxes)} boxes exceed "
                             f"max_spheres={S} / max_boxes={K}")
        pad_s = [Sphere(np.zeros(3), 1.0)] * (S - len(spheres))
        pad_b = [Box(np.zeros(3), np.ones(3))] * (K - len(boxes))
        empty_s = Sphere.stacked(jnp.zeros((0, 3)), jnp.zeros((0,)))
        empty_b = Box.stacked(jnp.zeros((0, 3)), jnp.zeros((0, 3)), jnp.zeros((0, 3, 3)))

        def stack(items, empty):
            return jax.tree.map(lambda *x: jnp.stack(x), *items) if items else empty

        return cls(
            spheres=stack(list(spheres) + pad_s, empty_s),
            sphere_mask=jnp.arange(S) < len(spheres),
            boxes=stack(list(boxes) + pad_b, empty_b),
            box_mask=jnp.arange(K) < len(boxes),
        )

    def moved(self, centers, radius=None) -> Obstacles:
        """The same obstacles with the spheres at `centers` (S, 3) or over time (L, S, 3), and
        radii `radius` (S,) or (L, S) (default: unchanged). Not validated: may be traced."""
        radius = self.spheres.radius if radius is None else radius
        return self.replace_stacked(spheres=Sphere.stacked(centers, radius))

    def over_horizon(self, centers, radius=None) -> Obstacles:
        """These obstacles as a solve sees them over its horizon: sphere centres (Np, S, 3), radii
        (S,) or (Np, S) (default: these), held as (Np, S) (a radius per step, margin or not: every
        horizon has the same structure, so one compiled solve serves them all)."""
        radius = self.spheres.radius if radius is None else radius
        return self.moved(centers, jnp.broadcast_to(radius, jnp.shape(centers)[:-1]))

    def at(self, j) -> Obstacles:
        """The obstacles at step j of a set over time (sphere centres (L, S, 3), radii (S,) or
        (L, S), a radius per step where a prediction margin grows them)."""
        radius = self.spheres.radius
        return self.moved(self.spheres.center[j], radius[j] if jnp.ndim(radius) == 2 else radius)

    @property
    def sphere_count(self) -> int:
        return self.sphere_mask.shape[-1]

    @property
    def box_count(self) -> int:
        return self.box_mask.shape[-1]

    @property
    def count(self) -> int:
        return self.sphere_count + self.box_count


# The pair functions work on 3-vectors split into their components: under vmap each component is
# a contiguous (B,) array, and XLA's CPU backend vectorises that far better than (B, 3) arrays
# reduced over their last axis (about 10x here, benchmarks/bench_geometry.py).


def _xyz(v):
    return v[0], v[1], v[2]


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _safe_sqrt(sq):
    """sqrt with a zero (not NaN) gradient at 0."""
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """|v| along `axis`, with a zero derivative where v = 0 (jnp.linalg.norm's is NaN there, in
    forward and reverse mode, and a reverse pass spreads it even from an unused output)."""
    return _safe_sqrt(jnp.sum(v * v, axis=axis))


def segment_point_distance(a: jax.Array, b: jax.Array, p: jax.Array) -> jax.Array:
    """Distance from point p to segment [a, b]; (3,), (3,), (3,) -> scalar. a == b is allowed."""
    a, b, p = _xyz(a), _xyz(b), _xyz(p)
    ab = tuple(bi - ai for ai, bi in zip(a, b, strict=True))
    ap = tuple(pi - ai for ai, pi in zip(a, p, strict=True))
    denom = _dot(ab, ab)
    safe = denom > 0
    t = jnp.clip(jnp.where(safe, _dot(ap, ab) / jnp.where(safe, denom, 1.0), 0.0), 0.0, 1.0)
    r = tuple(api - t * abi for api, abi in zip(ap, ab, strict=True))
    return _safe_sqrt(_dot(r, r))


def capsule_sphere_distance(a, b, capsule_radius, center, sphere_radius) -> jax.Array:
    """Surface-to-surface distance between the capsule of axis a-b (3,), (3,) and radius
    `capsule_radius` () and the sphere at `center` (3,) of radius `sphere_radius` (); negative
    when they overlap; () [m]."""
    return segment_point_distance(a, b, center) - capsule_radius - sphere_radius


def _box_local(box: Box, p):
    """A world point (component tuple) in the box's frame, relative to its centre."""
    d = tuple(pi - ci for pi, ci in zip(p, _xyz(box.center), strict=True))
    rot = box.rotation
    return tuple(rot[0, i] * d[0] + rot[1, i] * d[1] + rot[2, i] * d[2] for i in range(3))


def _local_sdf(local, h):
    """Signed distance of a point in box coordinates (component tuple) to the box [-h, h]."""
    excess = tuple(jnp.abs(local[i]) - h[i] for i in range(3))
    pos = tuple(jnp.maximum(e, 0.0) for e in excess)
    outside = _safe_sqrt(_dot(pos, pos))
    inside = jnp.minimum(jnp.maximum(jnp.maximum(excess[0], excess[1]), excess[2]), 0.0)
    return outside + inside


def _box_sdf_local(box: Box, p):
    """Signed distance of a point given as a component tuple in world coordinates."""
    return _local_sdf(_box_local(box, p), box.half_extents)


def box_signed_distance(box: Box, p: jax.Array) -> jax.Array:
    """Signed distance from p (3,) to a solid box: positive outside, minus the depth inside."""
    return _box_sdf_local(box, _xyz(p))


def _box_candidates(a, d, h):
    """Every point of [0, 1] where the box's signed distance along a + s d can be smallest.

    In box coordinates (a, d, h: (3,) each) the signed distance f(s) is convex and made of
    pieces: outside the box it is the root of sum_i max(|x_i(s)| - h_i, 0)^2, a convex piecewise
    quadratic whose pieces change where x_i(s) = +-h_i; inside it is max_i |x_i(s)| - h_i, a
    maximum of six lines. So its minimiser over [0, 1] is an end, a breakpoint x_i = +-h_i, the
    stationary point of the quadratic piece just after s = 0 or a breakpoint, or a crossing of
    two of the six lines. Returns (C,) candidates, C = 2 + 6 + 7 + 36, each clipped to [0, 1].
    """

    def ratio(num, den):
        ok = jnp.abs(den) > 0
        return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)

    # the six lines sigma x_i(s) - h_i, sigma = +-1: offsets c and slopes m, (6,)
    c = jnp.concatenate([a - h, -a - h])
    m = jnp.concatenate([d, -d])
    breaks = ratio(-c, m)  # where sigma x_i = h_i
    starts = jnp.concatenate([jnp.zeros(1, a.dtype), breaks])  # (7,)
    # the quadratic piece just after each start: the lines above zero there (a line on its own
    # breakpoint counts when it rises)
    value = c[None, :] + m[None, :] * starts[:, None]  # (7, 6)
    own = jnp.eye(7, 6, -1, dtype=bool)
    live = jnp.where(own, m[None, :] > 0, (value > 0) | ((value == 0) & (m[None, :] > 0)))
    stationary = ratio(-jnp.sum(jnp.where(live, c * m, 0.0), axis=1),
                       jnp.sum(jnp.where(live, m * m, 0.0), axis=1))
    crossings = ratio(c[None, :] - c[:, None], m[:, None] - m[None, :]).reshape(-1)
    ends = jnp.array([0.0, 1.0], a.dtype)
    return jnp.clip(jnp.concatenate([ends, breaks, stationary, crossings]), 0.0, 1.0)


def segment_box_distance(a: jax.Array, b: jax.Array, box: Box) -> jax.Array:
    """min over s in [0, 1] of the box's signed distance at a + s (b - a): scalar [m].

    Exact and loop-free: the signed distance of a box is convex and piecewise simple along a
    segment, so its minimum is at one of 51 candidate points found in closed form
    (`_box_candidates`). Negative when the segment enters the box (minus the depth of its deepest
    point). The candidates are constants for the derivative; the minimiser enters it through one
    Newton step (`_newton_refined`), so first and second derivatives are those of the minimum.
    """
    # the segment in the box's frame once; the candidates see it as a constant
    la = _box_local(box, _xyz(a))
    ld = tuple(bi - ai for ai, bi in zip(la, _box_local(box, _xyz(b)), strict=True))
    h = box.half_extents
    sg = jax.lax.stop_gradient
    la_c, ld_c, h_c = sg(jnp.stack(la)), sg(jnp.stack(ld)), sg(h)
    s = _box_candidates(la_c, ld_c, h_c)
    x = la_c[:, None] + ld_c[:, None] * s[None, :]  # (3, C)
    values = _local_sdf(tuple(x), h_c)
    # the candidate attaining the minimum, by two plain reductions (cheaper than argmin + gather)
    best = jnp.max(jnp.where(values <= jnp.min(values), s, 0.0))
    best = _newton_refined(la, ld, h, best)
    return _local_sdf(tuple(ai + best * di for ai, di in zip(la, ld, strict=True)), h)


def _newton_refined(la, ld, h, s0):
    """The minimiser s0 (a constant) as a differentiable function of the segment a + s d in
    the box's frame (la, ld: component tuples) and the half extents h.

    At a smooth interior minimum outside the box, one Newton step on the squared distance
    s1 = s0 - (D^2)' / (D^2)'' leaves the value at s0 but carries the minimiser's own derivative
    -f_sU / f_ss, so the second derivative of the distance is exact too (holding s fixed gives
    only the first, by Danskin's theorem). At an end, inside the box, at a breakpoint (a kink:
    the slope is not nil there) and where the segment runs almost parallel to the faces it
    is outside of (the distance is flat along it) the minimiser stays put: a Newton step there
    would leave the piece it is exact on. (In float32 a breakpoint's neighbouring excess rounds
    to 0, and a step of (D^2)' / (D^2)'' = 1e-6 / 7e-11 once put a point 0.12 m from a box
    4256 m from it, with non-finite derivatives of the clearance's Hessian;
    docs/geometry.md.)
    """
    x = tuple(ai + s0 * di for ai, di in zip(la, ld, strict=True))
    pos = tuple(jnp.maximum(jnp.abs(x[i]) - h[i], 0.0) for i in range(3))
    slope = sum(pos[i] * jnp.sign(x[i]) * ld[i] for i in range(3))
    curvature = sum(jnp.where(pos[i] > 0, ld[i] * ld[i], 0.0) for i in range(3))
    eps = jnp.finfo(jnp.result_type(curvature)).eps
    flat = curvature <= NEWTON_MIN_CURVATURE_ULPS * eps * _dot(ld, ld)
    smooth = ((s0 > 0) & (s0 < 1) & ~flat
              & (jnp.abs(slope) <= NEWTON_MAX_STEP * curvature))
    return jnp.where(smooth, s0 - slope / jnp.where(smooth, curvature, 1.0), s0)


def capsule_box_distance(a, b, capsule_radius, box: Box) -> jax.Array:
    """Capsule-to-box surface distance, negative when they overlap; scalar [m]."""
    return segment_box_distance(a, b, box) - capsule_radius


def link_distances(params: ArmParams, q: jax.Array, obstacles: Obstacles) -> jax.Array:
    """Distances from each moving link (2-4) to each obstacle slot, (3, S + K) [m].

    Empty slots read FAR.
    """
    start, end = link_segments(params, q)
    a, b, r = start[1:], end[1:], params.radii[1:]
    sph = obstacles.spheres
    d_s = jax.vmap(lambda a, b, r: jax.vmap(lambda c, R: capsule_sphere_distance(a, b, r, c, R))(
        sph.center, sph.radius))(a, b, r)
    d_b = jax.vmap(lambda a, b, r: jax.vmap(lambda box: capsule_box_distance(a, b, r, box))(
        obstacles.boxes))(a, b, r)
    d = jnp.concatenate([d_s, d_b], axis=1)
    mask = jnp.concatenate([obstacles.sphere_mask, obstacles.box_mask])
    return jnp.where(mask[None, :], d, FAR)


def clearance(params: ArmParams, q: jax.Array, obstacles: Obstacles) -> jax.Array:
    """D_o: the minimum distance between links 2-4 and all live obstacles, scalar [m]."""
    return jnp.min(link_distances(params, q, obstacles))


def soft_min(d: jax.Array, temperature) -> jax.Array:
    """-tau log sum exp(-d / tau) over the last axis: never above min(d), and below it by at
    most tau log(d.shape[-1]) (docs/geometry.md)."""
    return -temperature * jax.nn.logsumexp(-d / temperature, axis=-1)


def soft_clearance(params: ArmParams, q: jax.Array, obstacles: Obstacles,
                   temperature) -> jax.Array:
    """Smooth D_o for the optimiser: the soft minimum (`soft_min`) over all link-obstacle pairs.

    Never larger than `clearance`, and smaller by at most tau log(n_live_pairs) (docs/geometry.md).
    Empty slots contribute exp(-FAR / tau) = 0.
    """
    return soft_min(link_distances(params, q, obstacles).reshape(-1), temperature)
