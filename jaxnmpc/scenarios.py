"""Scenes for the closed loop: the paper's rectangle path (Fig. 4) and moving target (Fig. 10).

A `Scenario` holds arrays sampled at the sampling instants t_k = k T, k = 0 .. steps + lookahead,
so randomised scenes with the same shapes vmap together; `Scenario.from_functions` samples
jnp-traceable functions of time. The sizes and positions that the paper leaves open are chosen
and justified in docs/scenarios.md. Random scenes (`random_scenes`) and random single NMPC
problems (`random_problem`, the tests' and the benchmark's generator) are made here too.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import compiler
from jaxnmpc._pytree import leaf, pytree_dataclass, static
from jaxnmpc._validate import check, concrete
from jaxnmpc.geometry import Box, Obstacles, Sphere, clearance
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import JOINTS, SAMPLING_PERIOD, ArmParams

REACH = 1.2  # l2 + l3 + l4 [m]
LOOKAHEAD = 40  # samples beyond the run kept for the prediction horizon (N_p <= 40)
MODES = ("path", "target")
# [m] each coordinate of an unused (masked) sphere slot: far outside the arm's reach
UNUSED_SPHERE_CENTRE = 10.0


# eq. (9) as a family: r1 = a cos(w1 t) + b, r2 = c cos(w2 t), rotating at w2 about the base,
# height z0 + r2 sin(w3 t); the paper's values below
EQ9_NAMES = ("a", "w1", "b", "c", "w2", "w3", "z0")
EQ9 = (0.1, 0.06 * np.pi, 0.5, 0.2, 0.01 * np.pi, 0.05 * np.pi, -0.1)


def sample_times(n: int, T) -> jax.Array:
    """(n,) the sampling instants k T, k = 0..n-1 [s], in T's floating dtype."""
    return jnp.arange(n, dtype=jnp.result_type(T)) * T


def eq9_family(t, p=EQ9, phase=0.0):
    """A moving obstacle of the eq. (9) family: t [s], p (7,) as EQ9_NAMES, phase [rad] of the
    rotation about the base -> (3,) [m]. Differentiable in p."""
    a, w1, b, c, w2, w3, z0 = (p[i] for i in range(7))
    r1 = a * jnp.cos(w1 * t) + b
    r2 = c * jnp.cos(w2 * t)
    angle = w2 * t + phase
    return jnp.stack([r1 * jnp.cos(angle), r1 * jnp.sin(angle), z0 + r2 * jnp.sin(w3 * t)])


def paper_obstacle(t):
    """The moving obstacle of eq. (9): t [s] -> (3,) [m]."""
    return eq9_family(t)


def paper_target(t):
    """The moving target of eq. (10): t [s] -> (3,) [m]."""
    r3 = 0.2 * jnp.cos(0.06 * jnp.pi * t) + 0.5
    return jnp.stack([r3 * jnp.cos(0.01 * jnp.pi * t), r3 * jnp.sin(0.01 * jnp.pi * t),
                      0.5 + 0.2 * jnp.cos(0.01 * jnp.pi * t)])


@pytree_dataclass
class Scenario:
    """One closed-loop scene. Arrays have a leading time axis of length steps + 1 + LOOKAHEAD.

    Attributes:
      q0, qd0: (4,) initial joint angles [rad] and velocities [rad/s].
      desired: (L, 3) the path point, or the true target, at each sampling instant [m].
      sphere_centers: (L, S, 3) moving sphere obstacles [m].
      sphere_radius: (S,) [m]. sphere_mask: (S,) bool.
      boxes: Box with (K, ...) fields, static obstacles. box_mask: (K,) bool.
      T: sampling period [s].
      steps: number of control steps.
      mode: "path" (desired known ahead) or "target" (desired is measured and predicted).
    """

    q0: jax.Array = leaf(shape=JOINTS)
    qd0: jax.Array = leaf(shape=JOINTS)
    desired: jax.Array = leaf()  # shapes that depend on steps: checked below
    sphere_centers: jax.Array = leaf()
    sphere_radius: jax.Array = leaf()
    sphere_mask: jax.Array = leaf()
    boxes: Box = leaf()
    box_mask: jax.Array = leaf()
    T: jax.Array = leaf(shape=(), positive=True)
    steps: int = static(minimum=1)
    mode: str = static("path", choices=MODES)

    def __post_init__(self):
        L = self.steps + 1 + LOOKAHEAD
        S = np.shape(self.sphere_radius)[0] if np.ndim(self.sphere_radius) else None
        check("Scenario.desired", self.desired, shape=(L, 3))
        check("Scenario.sphere_centers", self.sphere_centers, shape=(L, S, 3))
        check("Scenario.sphere_radius", self.sphere_radius, positive=True)
        d = concrete(self.desired)
        if d is not None:
            far = np.linalg.norm(d[: self.steps + 1], axis=1) > REACH
            if far.any():
                k = int(np.argmax(far))
                warnings.warn(f"Scenario.desired: leaves the arm's reach ({REACH} m) first at "
                              f"t = {k * float(self.T):.1f} s", stacklevel=3)

    @classmethod
    def from_functions(cls, *, q0, duration, T=SAMPLING_PERIOD, desired, spheres=(), boxes=(),
                       mode="path", qd0=None, max_spheres=None, max_boxes=None) -> Scenario:
        """Sample jnp-traceable functions of time at t_k = k T.

        Args:
          q0: (4,) initial angles.
          duration: [s] of the run.
          T: sampling period [s].
          desired: t -> (3,) path point or target position.
          spheres: sequence of (center function t -> (3,), radius).
          boxes: sequence of Box (static).
        """
        check("Scenario.T", T, shape=(), positive=True)
        check("Scenario.duration", duration, shape=(), positive=True)
        steps = int(round(duration / T))
        t = sample_times(steps + 1 + LOOKAHEAD, T)
        sphere_list = [Sphere(np.zeros(3), r) for _, r in spheres]
        obs = Obstacles.create(sphere_list, list(boxes), max_spheres, max_boxes)
        S = obs.sphere_mask.shape[0]
        centers = [jax.vmap(fn)(t) for fn, _ in spheres]
        centers += [jnp.full((t.shape[0], 3), UNUSED_SPHERE_CENTRE)] * (S - len(spheres))
        centers = jnp.stack(centers, axis=1) if centers else jnp.zeros((t.shape[0], 0, 3))
        return cls(q0=jnp.asarray(q0, float), qd0=jnp.zeros(4) if qd0 is None else qd0,
                   desired=jax.vmap(desired)(t), sphere_centers=centers,
                   sphere_radius=obs.spheres.radius, sphere_mask=obs.sphere_mask,
                   boxes=obs.boxes, box_mask=obs.box_mask, T=jnp.asarray(T, float), mode=mode,
                   steps=steps)

    def obstacles(self, k) -> Obstacles:
        """The true obstacles at sample k."""
        return Obstacles(spheres=Sphere.stacked(self.sphere_centers[k], self.sphere_radius),
                         sphere_mask=self.sphere_mask, boxes=self.boxes, box_mask=self.box_mask)

    @property
    def duration(self) -> float:
        return self.steps * float(self.T)


# --- the paper's scenes (choices in docs/scenarios.md) -------------------------------------------

SPHERE_RADIUS = 0.1
RECT_AZIMUTH = np.deg2rad(30.0)
RECT_RADIUS = 0.75
RECT_WIDTH, RECT_HEIGHT = 0.30, 0.20
RECT_CENTER_Z = 0.0


def rectangle_path(t, period=60.0):
    """A closed rectangle traversed at constant speed once per `period`: t -> (3,).

    It lies in the vertical plane at 0.75 m from the base axis, facing azimuth 30 deg, where the
    sphere of eq. (9) crosses the arm near t = 17 s.
    """
    w, h = RECT_WIDTH, RECT_HEIGHT
    perimeter = 2 * (w + h)
    s = jnp.mod(t / period, 1.0) * perimeter
    # corners in (tangential u, vertical v), counter-clockwise from the lower left
    u = jnp.where(s < w, -w / 2 + s,
                  jnp.where(s < w + h, w / 2,
                            jnp.where(s < 2 * w + h, w / 2 - (s - w - h), -w / 2)))
    v = jnp.where(s < w, -h / 2,
                  jnp.where(s < w + h, -h / 2 + (s - w),
                            jnp.where(s < 2 * w + h, h / 2, h / 2 - (s - 2 * w - h))))
    radial = jnp.array([np.cos(RECT_AZIMUTH), np.sin(RECT_AZIMUTH), 0.0])
    tangential = jnp.array([-np.sin(RECT_AZIMUTH), np.cos(RECT_AZIMUTH), 0.0])
    centre = RECT_RADIUS * radial + jnp.array([0.0, 0.0, RECT_CENTER_Z])
    return centre + u * tangential + v * jnp.array([0.0, 0.0, 1.0])


def paper_cube_rectangle() -> Box:
    return Box(np.array([0.303, 0.175, 0.52]), np.full(3, 0.07))


def paper_cube_target() -> Box:
    return Box(np.array([0.35, 0.40, 0.05]), np.full(3, 0.07))


RECTANGLE_Q0 = (0.35, 0.45, -1.2, 0.55)
TARGET_Q0 = (-0.3, -0.5, 0.3, 0.2)


def rectangle(duration: float = 90.0, T: float = SAMPLING_PERIOD) -> Scenario:
    """Fig. 4: the rectangle path with the static cube and the moving sphere of eq. (9)."""
    return Scenario.from_functions(
        q0=RECTANGLE_Q0, duration=duration, T=T, desired=rectangle_path,
        spheres=[(paper_obstacle, SPHERE_RADIUS)], boxes=[paper_cube_rectangle()], mode="path")


def moving_target(duration: float = 60.0, T: float = SAMPLING_PERIOD) -> Scenario:
    """Fig. 10: the target of eq. (10), the static cube and the moving sphere of eq. (9)."""
    return Scenario.from_functions(
        q0=TARGET_Q0, duration=duration, T=T, desired=paper_target,
        spheres=[(paper_obstacle, SPHERE_RADIUS)], boxes=[paper_cube_target()], mode="target")


def time_scaled_spheres(scenario: Scenario, speed) -> Scenario:
    """The same scene with the spheres moving `speed` times as fast: centres c(speed * t),
    linearly interpolated between samples and held at the last one beyond the arrays' end."""
    t = sample_times(scenario.sphere_centers.shape[0], scenario.T)
    flat = scenario.sphere_centers.reshape(t.shape[0], -1)
    scaled = jax.vmap(lambda col: jnp.interp(speed * t, t, col), in_axes=1, out_axes=1)(flat)
    return scenario.replace(sphere_centers=scaled.reshape(scenario.sphere_centers.shape))


def random_scenes(seed: int, n: int, duration: float = 30.0,
                  T: float = SAMPLING_PERIOD) -> tuple[Scenario, jax.Array, jax.Array]:
    """n random path-following scenes, stacked (leaves with a leading axis n); docs/scenarios.md.

    Each: a random reachable start pose; an ellipse through the start tip in a random vertical
    plane, traversed once in 30-60 s; one sphere of the eq. (9) family (random radius 6-12 cm,
    rates, phases) timed to cross the path during the run; one static 10 cm cube beside the path.

    Returns:
      (scenes, eq9 (n, 7) the spheres' `eq9_family` parameters, phase (n,) their phases).
    """
    rng = np.random.default_rng(seed)
    params = ArmParams.paper()
    # jitted: eagerly, each call would dispatch op by op
    fk, clear = compiler.jit(forward_kinematics), compiler.jit(clearance)
    steps = int(round(duration / T))
    t = np.arange(steps + 1 + LOOKAHEAD) * T
    up = np.array([0.0, 0.0, 1.0])
    scenes, eq9, phases = [], [], []
    while len(scenes) < n:
        q0 = rng.uniform([-np.pi, 0.2, -1.6, -0.2], [np.pi, 0.7, -0.8, 0.8])
        tip = np.asarray(fk(params, jnp.asarray(q0)))
        radial = np.hypot(tip[0], tip[1])
        az = np.arctan2(tip[1], tip[0])
        tangent = np.array([-np.sin(az), np.cos(az), 0.0])
        ax_u, ax_v = rng.uniform(0.06, 0.15, 2)
        phi = rng.choice([-1.0, 1.0]) * 2 * np.pi * t / rng.uniform(30.0, 60.0)
        path = (tip[None, :] + ax_u * np.sin(phi)[:, None] * tangent[None, :]
                + ax_v * (1 - np.cos(phi))[:, None] * up[None, :])
        if not 0.45 <= radial <= 0.9 or np.max(np.linalg.norm(path, axis=1)) > 0.95 * REACH:
            continue
        t_cross = rng.uniform(0.3, 0.7) * duration
        w2 = rng.choice([-1.0, 1.0]) * rng.uniform(0.005, 0.02) * np.pi
        p = np.array([rng.uniform(0.03, 0.1), rng.uniform(0.02, 0.08) * np.pi,
                      radial + rng.uniform(-0.05, 0.05), rng.uniform(0.05, 0.2), w2,
                      rng.uniform(0.02, 0.08) * np.pi, tip[2] + ax_v + rng.uniform(-0.1, 0.1)])
        phase = az - w2 * t_cross
        centers = np.asarray(eq9_family(t, p, phase)).T
        side = rng.choice([-1.0, 1.0])
        cube = Box(tip + side * (ax_u + rng.uniform(0.12, 0.2)) * tangent
                   + np.array([0.0, 0.0, rng.uniform(-0.05, 0.15)]), np.full(3, 0.05))
        obs = Obstacles.create([Sphere(centers[0], rng.uniform(0.06, 0.12))], [cube])
        if float(clear(params, jnp.asarray(q0), obs)) < 0.05:
            continue  # the arm would start in contact
        scenes.append(Scenario(
            q0=jnp.asarray(q0), qd0=jnp.zeros(4), desired=jnp.asarray(path),
            sphere_centers=jnp.asarray(centers[:, None, :]), sphere_radius=obs.spheres.radius,
            sphere_mask=obs.sphere_mask, boxes=obs.boxes, box_mask=obs.box_mask,
            T=jnp.asarray(T, float), mode="path", steps=steps))
        eq9.append(p)
        phases.append(phase)
    return (jax.tree.map(lambda *x: jnp.stack(x), *scenes), jnp.asarray(np.array(eq9)),
            jnp.asarray(np.array(phases)))


# --- single NMPC problems (the tests' and the benchmark's generator) -----------------------------

# [m] the sphere (its centre moves per seed) and the box of `random_problem`, as NumPy values:
# built into JAX arrays per call, in the precision then in force
PROBLEM_SPHERE_CENTRE, PROBLEM_SPHERE_RADIUS = np.array([0.5, 0.0, -0.1]), 0.1
PROBLEM_BOX_CENTRE, PROBLEM_BOX_HALF = np.array([0.5, -0.4, -0.3]), np.full(3, 0.08)


def random_problem(seed: int, tight: bool = False, params: ArmParams | None = None):
    """A realistic problem: a random reachable pose, a desired path nearby, the sphere close.

    Returns (x0 (8,), desired (5, 3), Obstacles with centres (5, 1, 3)) in JAX's default float.
    tight: velocity bounds close to the start's speeds (for tests of active constraints).
    """
    params = ArmParams.paper() if params is None else params
    r = np.random.default_rng(seed)
    q = r.uniform([-0.5, -0.6, -0.5, -0.5], [0.5, 0.3, 1.2, 1.0])
    scale = np.array([0.03, 0.03, 0.2, 0.2]) if tight else np.array([0.05, 0.05, 0.5, 0.5])
    qd = r.uniform(-1, 1, 4) * scale
    x0 = jnp.asarray(np.concatenate([q, qd]))
    tip = forward_kinematics(params, x0[:4])
    desired = ((tip + jnp.asarray(r.normal(size=3)) * 0.05)[None, :]
               + jnp.arange(1.0, 6.0)[:, None] * jnp.asarray(r.normal(size=3))[None, :] * 0.01)
    centre = PROBLEM_SPHERE_CENTRE + r.normal(size=3) * 0.1
    base = Obstacles.create([Sphere(PROBLEM_SPHERE_CENTRE, PROBLEM_SPHERE_RADIUS)],
                            [Box(PROBLEM_BOX_CENTRE, PROBLEM_BOX_HALF)])
    obstacles = Obstacles.over_horizon(jnp.broadcast_to(jnp.asarray(centre), (5, 1, 3)),
                                       base.spheres.radius, base.sphere_mask, base.boxes,
                                       base.box_mask)
    return x0, desired, obstacles
