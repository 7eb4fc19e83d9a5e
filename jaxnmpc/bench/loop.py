"""Section 2: each peer as the controller of the rectangle scene, host-side, one sample at a
time: the same measurements, predictors, plant and metrics as `closed_loop`, with the peer's
solve in place of `solver.solve`."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import closed_loop, compiler, controller, dynamics, scenarios
from jaxnmpc.bench.peer import Peer
from jaxnmpc.bench.problems import Problems, f32
from jaxnmpc.geometry import clearance
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams

__all__ = ["run", "TRANSIENT"]

TRANSIENT = 10.0  # [s] excluded from the tracking error, as in `metrics.summary`


def _stages(scene: scenarios.Scenario, params: ArmParams):
    """The jitted pieces around the solve: perceive and pose the problem; move the plant."""
    world = controller.World.from_scenario(scene)

    @compiler.jit
    def pose(ctl: controller.ControllerState, x, key, k):
        key, k_meas = jax.random.split(key)
        z = closed_loop.measure(k_meas, scene, k, closed_loop.MeasurementNoise())
        ctl = controller.perceive(ctl, z, tracked=False)
        desired = closed_loop.desired_horizon(scene, k, ctl.config.Np)
        _, path, obstacles = controller.horizon_obstacles(ctl, x, world, desired)
        q = x[:4]
        dp = jnp.linalg.norm(forward_kinematics(params, q) - scene.desired[k])
        return ctl, key, path, obstacles, dp, clearance(params, q, scene.obstacles.at(k))

    @compiler.jit
    def move(x, V):
        return dynamics.discrete_step(params, x, V, scene.T, closed_loop.PLANT_SUBSTEPS)

    return pose, move


def run(peer: Peer, config, duration: float = 60.0, log=print,
        keep_problems: bool = False) -> tuple[dict, Problems | None]:
    """The rectangle scene for `duration` s with `peer` deciding.

    Returns:
      ({tracking, the minimum true clearance, wall seconds per step (the whole sample:
      perceive, solve, plant)}, the problems posed at each step if keep_problems, else None).
    """
    scene = f32(scenarios.rectangle(duration=duration))
    params = f32(ArmParams.paper())
    pose, move = _stages(scene, params)
    init = closed_loop.initial_state(scene, config, params, jax.random.PRNGKey(0))
    x, ctl, key = init.x, init.controller, init.key
    jax.block_until_ready((pose(ctl, x, key, 0), move(x, jnp.zeros(4, x.dtype))))  # compile
    state, dp, clear, walls, fails, posed = None, [], [], [], 0, []
    for k in range(scene.steps):
        t0 = time.perf_counter()
        ctl, key, path, obstacles, d, c = pose(ctl, x, key, k)
        problem = Problems(x[None], path[None], jax.tree.map(lambda a: a[None], obstacles))
        with jax.enable_x64(peer.x64):
            U, ok, state = peer.solve(problem, 0, state)
        x = jax.block_until_ready(move(x, jnp.asarray(U[0], x.dtype)))
        walls.append(time.perf_counter() - t0)
        dp.append(float(d))
        clear.append(float(c))
        fails += ok is False
        if keep_problems:
            posed.append(problem)
    t = np.arange(len(dp)) * scene.T
    dp, after = np.asarray(dp), t >= TRANSIENT
    late = dp[after]  # empty for a run within the transient: those figures are None
    out = {"steps": len(dp),
           "rms_tracking_error_m": float(np.sqrt(np.mean(late**2))) if late.size else None,
           "max_tracking_error_m": float(np.max(late)) if late.size else None,
           "min_clearance_m": float(np.min(clear)),
           "collision_steps": int(np.sum(np.asarray(clear) <= 0)),
           "median_step_s": float(np.median(walls)), "p95_step_s": float(np.percentile(walls, 95)),
           "unsuccessful_solves": int(fails)}
    log(f"[bench] loop {peer.key}: rms {out['rms_tracking_error_m']} m, "
        f"min clearance {1e3 * out['min_clearance_m']:.1f} mm, "
        f"{1e3 * out['median_step_s']:.1f} ms per step")
    problems = (jax.tree.map(lambda *a: jnp.concatenate(a), *posed) if keep_problems else None)
    return out, problems
