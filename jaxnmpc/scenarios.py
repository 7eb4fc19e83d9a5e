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
from jaxnmpc._validate import check, concrete, positive_float
from jaxnmpc.geometry import Box, Obstacles, Sphere, clearance
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import JOINTS, SAMPLING_PERIOD, ArmParams

__all__ = ["ADVERSARIAL", "adversarial_scenes", "APPROACH", "EQ9", "eq9_family", "EQ9_NAMES",
           "LOOKAHEAD", "MODES", "motion_scenes", "MOTIONS", "moving_target",
           "paper_cube_rectangle", "paper_cube_target", "paper_obstacle", "paper_target",
           "PROBLEM_BOX_CENTRE", "PROBLEM_BOX_HALF", "PROBLEM_SPHERE_CENTRE",
           "PROBLEM_SPHERE_RADIUS", "random_problem", "random_scenes", "REACH", "RECT_AZIMUTH",
           "RECT_CENTER_Z", "RECT_HEIGHT", "RECT_RADIUS", "RECT_WIDTH", "rectangle",
           "rectangle_path", "RECTANGLE_Q0", "sample_times", "Scenario", "SPHERE_RADIUS",
           "START_CLEARANCE", "TARGET_Q0", "time_scaled_spheres", "UNUSED_SPHERE_CENTRE", "UP"]

REACH = 1.2  # l2 + l3 + l4 [m]
LOOKAHEAD = 40  # samples beyond the run kept for the prediction horizon (N_p <= 40)
MODES = ("path", "target")
# [m] each coordinate of an unused (masked) sphere slot: far outside the arm's reach
UNUSED_SPHERE_CENTRE = 10.0
START_CLEARANCE = 0.05  # [m] a random scene's arm starts at least this far from every obstacle
UP = np.array([0.0, 0.0, 1.0])


# eq. (9) as a family: r1 = a cos(w1 t) + b, r2 = c cos(w2 t), rotating at w2 about the base,
# height z0 + r2 sin(w3 t); the paper's values below
EQ9_NAMES = ("a", "w1", "b", "c", "w2", "w3", "z0")
EQ9 = (0.1, 0.06 * np.pi, 0.5, 0.2, 0.01 * np.pi, 0.05 * np.pi, -0.1)


def sample_times(n: int, T: float, dtype=None) -> jax.Array:
    """(n,) the sampling instants k T, k = 0..n-1 [s], in `dtype` (default: JAX's float)."""
    return jnp.arange(n, dtype=jnp.result_type(float) if dtype is None else dtype) * T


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
      obstacles: `geometry.Obstacles` over time: sphere centres (L, S, 3) and radii (S,) [m],
        sphere_mask (S,), static boxes (K, ...) and box_mask (K,).
      T: sampling period [s] (static: the samples are made at it).
      steps: number of control steps.
      mode: "path" (desired known ahead) or "target" (desired is measured and predicted).
      sphere_seen: (L, S) bool, whether each sphere is measured at each instant (a sensor's
        gaps: unseen is a missing measurement, NaN); None (default): always.
    """

    q0: jax.Array = leaf(shape=JOINTS)
    qd0: jax.Array = leaf(shape=JOINTS)
    desired: jax.Array = leaf()  # shapes that depend on steps: checked below
    obstacles: Obstacles = leaf()
    T: float = static(positive=True)
    steps: int = static(minimum=1)
    mode: str = static("path", choices=MODES)
    sphere_seen: jax.Array | None = leaf(None)

    def __post_init__(self):
        L = self.steps + 1 + LOOKAHEAD
        sph = self.obstacles.spheres
        S = np.shape(sph.radius)[0] if np.ndim(sph.radius) else None
        check("Scenario.desired", self.desired, shape=(L, 3))
        check("Scenario.obstacles.spheres.center", sph.center, shape=(L, S, 3))
        if self.sphere_seen is not None and np.shape(self.sphere_seen) != (L, S):
            raise ValueError(f"Scenario.sphere_seen: expected shape {(L, S)}, got "
                             f"{np.shape(self.sphere_seen)}")
        check("Scenario.obstacles.spheres.radius", sph.radius, positive=True)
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
        T = positive_float("Scenario.T", T)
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
                   desired=jax.vmap(desired)(t), obstacles=obs.moved(centers), T=T, mode=mode,
                   steps=steps)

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
    centers = scenario.obstacles.spheres.center
    t = sample_times(centers.shape[0], scenario.T, centers.dtype)
    flat = centers.reshape(t.shape[0], -1)
    scaled = jax.vmap(lambda col: jnp.interp(speed * t, t, col), in_axes=1, out_axes=1)(flat)
    return scenario.replace(obstacles=scenario.obstacles.moved(scaled.reshape(centers.shape)))


def _start_and_path(rng, fk, params: ArmParams, t: np.ndarray):
    """A random reachable start pose q0 (4,) of the arm `params` (its tip by `fk`, a jitted
    `forward_kinematics`) and an ellipse through its tip in a vertical plane,
    traversed once in 30-60 s; None when the draw is rejected (the tip too near or far from the
    base axis, or the path beyond 95% of the reach).

    Returns:
      (q0, tip (3,), path (L, 3), tangent (3,) of the plane, ax_u, ax_v the half axes [m]).
    """
    q0 = rng.uniform([-np.pi, 0.2, -1.6, -0.2], [np.pi, 0.7, -0.8, 0.8])
    tip = np.asarray(fk(params, jnp.asarray(q0)))
    radial = np.hypot(tip[0], tip[1])
    az = np.arctan2(tip[1], tip[0])
    tangent = np.array([-np.sin(az), np.cos(az), 0.0])
    ax_u, ax_v = rng.uniform(0.06, 0.15, 2)
    phi = rng.choice([-1.0, 1.0]) * 2 * np.pi * t / rng.uniform(30.0, 60.0)
    path = (tip[None, :] + ax_u * np.sin(phi)[:, None] * tangent[None, :]
            + ax_v * (1 - np.cos(phi))[:, None] * UP[None, :])
    if not 0.45 <= radial <= 0.9 or np.max(np.linalg.norm(path, axis=1)) > 0.95 * REACH:
        return None
    return q0, tip, path, tangent, ax_u, ax_v


def _side_cube(rng, tip, tangent, ax_u) -> Box:
    """The static 10 cm cube of a random scene, beside its path."""
    side = rng.choice([-1.0, 1.0])
    return Box(tip + side * (ax_u + rng.uniform(0.12, 0.2)) * tangent
               + np.array([0.0, 0.0, rng.uniform(-0.05, 0.15)]), np.full(3, 0.05))


def _scene(q0, path, centers, radius, cube, T, steps, seen=None) -> Scenario:
    obs = Obstacles.create([Sphere(centers[0], radius)], [cube])
    return Scenario(
        q0=jnp.asarray(q0), qd0=jnp.zeros(4), desired=jnp.asarray(path),
        obstacles=obs.moved(jnp.asarray(centers[:, None, :])), T=T, mode="path", steps=steps,
        sphere_seen=None if seen is None else jnp.asarray(seen[:, None]))


def _stack(scenes: list[Scenario]) -> Scenario:
    # on the host: an eager jnp.stack of n arrays compiles a concatenation of n operands
    return jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *scenes)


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
    scenes, eq9, phases = [], [], []
    while len(scenes) < n:
        drawn = _start_and_path(rng, fk, params, t)
        if drawn is None:
            continue
        q0, tip, path, tangent, ax_u, ax_v = drawn
        radial, az = np.hypot(tip[0], tip[1]), np.arctan2(tip[1], tip[0])
        t_cross = rng.uniform(0.3, 0.7) * duration
        w2 = rng.choice([-1.0, 1.0]) * rng.uniform(0.005, 0.02) * np.pi
        p = np.array([rng.uniform(0.03, 0.1), rng.uniform(0.02, 0.08) * np.pi,
                      radial + rng.uniform(-0.05, 0.05), rng.uniform(0.05, 0.2), w2,
                      rng.uniform(0.02, 0.08) * np.pi, tip[2] + ax_v + rng.uniform(-0.1, 0.1)])
        phase = az - w2 * t_cross
        centers = np.asarray(eq9_family(t, p, phase)).T
        cube = _side_cube(rng, tip, tangent, ax_u)
        scene = _scene(q0, path, centers, rng.uniform(0.06, 0.12), cube, T, steps)
        if float(clear(params, jnp.asarray(q0), scene.obstacles.at(0))) < START_CLEARANCE:
            continue  # the arm would start in contact
        scenes.append(scene)
        eq9.append(p)
        phases.append(phase)
    return _stack(scenes), jnp.asarray(np.array(eq9)), jnp.asarray(np.array(phases))


# --- adversarial motions (docs/scenarios.md): what a predictor of smooth motion cannot foresee --

MOTIONS = ("random", "adversarial")  # the Monte-Carlo families (`jaxnmpc monte-carlo --motions`)
ADVERSARIAL = ("zigzag", "turns", "stop_and_go", "gaps")
APPROACH = 20.0  # [s] a shorter run's adversarial sphere is aimed as in a run of this length


def _unit(v):
    return v / np.linalg.norm(v)


def _triangle(x):
    """A triangle wave of period 1 and amplitude 1 (0 at x = 0)."""
    f = np.mod(x + 0.25, 1.0)
    return 4 * np.abs(f - 0.5) - 1


def _zigzag(rng, t, anchor, t_cross, across):
    """Drifting across the path at 1-3 cm/s while swinging in a triangle wave of 3-8 cm
    amplitude and 3-8 s period along a random direction (up to 14 cm/s, reversing at once)."""
    drift = rng.uniform(0.01, 0.03) * across
    swing = _unit(rng.normal(size=3)) * rng.uniform(0.03, 0.08)
    wave = _triangle(t / rng.uniform(3.0, 8.0) + rng.uniform())
    return anchor + (t - t_cross)[:, None] * drift + wave[:, None] * swing


def _turns(rng, t, anchor, t_cross, across):
    """A constant speed of 2-6 cm/s whose direction changes abruptly every 2-6 s, each new
    heading drawn around the direction back to the path's crossing point."""
    speed, dt = rng.uniform(0.02, 0.06), t[1] - t[0]
    start = anchor - speed * t_cross * across  # heading straight for the crossing point
    c, heading, next_turn = np.empty((t.shape[0], 3)), across, rng.uniform(2.0, 6.0)
    c[0] = start
    for k in range(1, t.shape[0]):
        if t[k] >= next_turn:
            back = anchor - c[k - 1]
            heading = _unit(rng.normal(size=3) + 2.0 * back / max(np.linalg.norm(back), 1e-3))
            next_turn = t[k] + rng.uniform(2.0, 6.0)
        c[k] = c[k - 1] + speed * dt * heading
    return c


def _stop_and_go(rng, t, anchor, t_cross, across):
    """Along a line across the path: moving at 2-8 cm/s for 1-4 s, then still for 1-3 s, and
    again, reversing at a third of the restarts; through the crossing point at t_cross."""
    dt = t[1] - t[0]
    v, s, moving, until = np.zeros(t.shape[0]), 0.0, True, rng.uniform(1.0, 4.0)
    speed = rng.uniform(0.02, 0.08)
    for k in range(t.shape[0]):
        if t[k] >= until:
            moving = not moving
            until = t[k] + (rng.uniform(1.0, 4.0) if moving else rng.uniform(1.0, 3.0))
            if moving:
                speed = rng.uniform(0.02, 0.08) * (-1.0 if rng.uniform() < 1 / 3 else 1.0)
        s += speed * dt if moving else 0.0
        v[k] = s
    v -= np.interp(t_cross, t, v)
    return anchor + v[:, None] * across


def _gaps(rng, t, seen):
    """Measurement gaps of 1-3 s at random instants, and 20% of the other samples dropped."""
    seen[rng.uniform(size=t.shape[0]) < 0.2] = False
    for _ in range(rng.integers(2, 5)):
        start = rng.uniform(0.0, t[-1])
        seen[(t >= start) & (t < start + rng.uniform(1.0, 3.0))] = False
    seen[0] = True  # a predictor needs one sighting to place the sphere at all
    return seen


def adversarial_scenes(seed: int, n: int, duration: float = 30.0,
                       T: float = SAMPLING_PERIOD) -> tuple[Scenario, list[str]]:
    """n path-following scenes whose sphere moves as a predictor of smooth motion cannot
    foresee, the families `ADVERSARIAL` in turn: zigzags (triangle waves), abrupt turns,
    stop-and-go, and the abrupt turns seen through gaps and dropouts. The start, path and cube
    are drawn as `random_scenes` draws them; the sphere (radius 6-12 cm) is aimed at the path
    at a random instant between 30% and 70% of the run (of `APPROACH` s for a shorter run).
    docs/scenarios.md.

    Returns:
      (scenes stacked, each with `sphere_seen`; the family of each scene (n,)).
    """
    rng = np.random.default_rng(seed)
    params = ArmParams.paper()
    fk, clear = compiler.jit(forward_kinematics), compiler.jit(clearance)
    steps = int(round(duration / T))
    t = np.arange(steps + 1 + LOOKAHEAD) * T
    scenes, families = [], []
    while len(scenes) < n:
        family = ADVERSARIAL[len(scenes) % len(ADVERSARIAL)]
        drawn = _start_and_path(rng, fk, params, t)
        if drawn is None:
            continue
        q0, tip, path, tangent, ax_u, ax_v = drawn
        # a short run keeps the crossing of a 20-s one, so the sphere starts away from the arm
        k_cross = int(rng.uniform(0.3, 0.7) * max(steps, APPROACH / T))
        # the sphere crosses the path at its point of then, moving across the path's plane
        anchor = path[k_cross] + rng.uniform(-0.05, 0.05, 3)
        across = _unit(np.cross(tangent, UP) * rng.choice([-1.0, 1.0])
                       + rng.uniform(-0.5, 0.5) * UP)
        motion = _zigzag if family == "zigzag" else _stop_and_go if family == "stop_and_go" \
            else _turns
        centers = motion(rng, t, anchor, t[k_cross], across)
        seen = np.ones(t.shape[0], bool)
        if family == "gaps":
            seen = _gaps(rng, t, seen)
        cube = _side_cube(rng, tip, tangent, ax_u)
        scene = _scene(q0, path, centers, rng.uniform(0.06, 0.12), cube, T, steps, seen)
        if float(clear(params, jnp.asarray(q0), scene.obstacles.at(0))) < START_CLEARANCE:
            continue
        scenes.append(scene)
        families.append(family)
    return _stack(scenes), families


def motion_scenes(motions: str, seed: int, n: int, duration: float = 30.0
                  ) -> tuple[Scenario, list[str]]:
    """n scenes of a Monte-Carlo family (`MOTIONS`), `random_scenes` or `adversarial_scenes`,
    and the motion of each scene (n,) ("random", or its adversarial family)."""
    if motions not in MOTIONS:
        raise ValueError(f"motions: expected one of {MOTIONS}, got {motions!r}")
    if motions == "random":
        return random_scenes(seed, n, duration)[0], ["random"] * n
    return adversarial_scenes(seed, n, duration)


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
    obstacles = base.over_horizon(jnp.broadcast_to(jnp.asarray(centre), (5, 1, 3)))
    return x0, desired, obstacles
