"""The neuro-NMPC loop of the paper's Fig. 3 as one jitted `lax.scan`, and its metrics.

At each sampling instant: measure the moving obstacles (and the target), with noise and faults
-> `controller.step` (update each object's online predictor, predict over N_p, solve the NMPC
warm-started, take the first move) -> advance the plant, integrated more finely than the
controller's model and possibly with other parameters (`plant_params`), as a real plant would
differ -> record. `sample` is all of it but the plant's motion, so another plant (MuJoCo:
`mujoco_plant`) reuses it and gets the same Trace.

`simulate` compiles one program per scene mode and step count; a scene padded by `pad` runs
in the program that scenes of either mode and of up to a given number of steps share (the mode
a traced flag, the padded tail skipped): `jaxnmpc paper` compiles its two scenes once.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import controller, dynamics, nmpc, predictor, solver
from jaxnmpc.geometry import clearance, safe_norm
from jaxnmpc.kinematics import forward_kinematics, manipulability
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

__all__ = ["desired_horizon", "foresight", "initial_state", "LoopState", "measure",
           "MeasurementNoise", "pad", "Padded", "PLANT_SUBSTEPS", "record", "REMAT_POLICY",
           "sample", "simulate", "Trace"]

PLANT_SUBSTEPS = 4  # docs/model.md: 4e-7 m tip error over 20 s
# what a checkpointed step keeps for its backward pass: the implicit solves' iterates (a few
# hundred numbers per step), everything else recomputed
REMAT_POLICY = jax.checkpoint_policies.save_only_these_names(solver.SOLUTION)


class MeasurementNoise(NamedTuple):
    """How the obstacles and the target are measured (all traced, so they sweep).

    noise: std of Gaussian noise on each coordinate [m]; dropout: probability a measurement is
    missing (NaN); outlier: probability it is replaced by one 1 m away.
    """

    noise: jax.Array = 0.0
    dropout: jax.Array = 0.0
    outlier: jax.Array = 0.0


class Trace(NamedTuple):
    """Per sampling instant k (leading axis K = scenario.steps)."""

    t: jax.Array  # (K,) time [s]
    q: jax.Array  # (K, 4) joint angles at t_k
    qd: jax.Array  # (K, 4) joint velocities at t_k
    V: jax.Array  # (K, 4) voltages applied over [t_k, t_k+1)
    tip: jax.Array  # (K, 3) end-effector at t_k
    desired: jax.Array  # (K, 3) path point or true target at t_k
    spheres: jax.Array  # (K, S, 3) true sphere centres at t_k
    predicted_spheres: jax.Array  # (K, S, Np, 3) predicted centres at t_k+1..t_k+Np
    margin: jax.Array  # (K, S, Np) [m] the prediction margin each predicted sphere was grown by
    predicted_target: jax.Array  # (K, Np, 3) predicted target (mode "target"; else the path)
    clearance: jax.Array  # (K,) true D_o at t_k, exact geometry [m]
    tracking_error: jax.Array  # (K,) |tip - desired| at t_k [m] (D_p unsmoothed)
    horizon_error: jax.Array  # (K, S + 1) max over the horizon of |prediction - truth| [m]
    one_step_error: jax.Array  # (K, S + 1) |one-step prediction - truth| [m]
    manipulability: jax.Array  # (K,) sqrt(det(J J^T))
    cost: jax.Array  # (K,) NMPC cost at the solution
    violation: jax.Array  # (K,) max predicted constraint violation of the applied plan
    warm_violation: jax.Array  # (K,) the same of the shifted previous plan
    iterations: jax.Array  # (K,) inner iterations used
    status: jax.Array  # (K,) int32 the solve's status (`solver.STATUS`)
    test: jax.Array  # (K,) int32 the test that certified it (`solver.TESTS`)
    regularised: jax.Array  # (K,) bool the solve's implicit derivative was regularised
    # (a singular KKT matrix; only where it is taken: `solver.SolveResult.regularised`)
    skipped: jax.Array  # (K, S + 1) cumulative missing measurements per object
    rejected: jax.Array  # (K, S + 1) cumulative outliers rejected per object


    @property
    def converged(self) -> jax.Array:
        """(K,) bool: the solve ended at a certified stationary point."""
        return self.status == solver.CONVERGED

    @property
    def fallback(self) -> jax.Array:
        """(K,) bool: the solve fell back on the shifted previous plan."""
        return self.status == solver.FALLBACK


class LoopState(NamedTuple):
    x: jax.Array  # (8,) plant state (q, qd)
    controller: controller.ControllerState
    key: jax.Array  # PRNG key of the measurement faults


def _measure(key, truth, m: MeasurementNoise):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    z = truth + m.noise * jax.random.normal(k1, truth.shape, truth.dtype)
    direction = jax.random.normal(k4, truth.shape, truth.dtype)
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    z = jnp.where(jax.random.uniform(k3, truth.shape[:-1] + (1,)) < m.outlier, truth + direction, z)
    return jnp.where(jax.random.uniform(k2, truth.shape[:-1] + (1,)) < m.dropout, jnp.nan, z)


def measure(key: jax.Array, scenario: Scenario, k, m: MeasurementNoise) -> controller.Measurements:
    """The spheres and the target of sample k as a sensor with noise and faults `m` sees them."""
    S = scenario.obstacles.sphere_count
    truth = jnp.concatenate([scenario.obstacles.spheres.center[k], scenario.desired[k][None]])
    z = _measure(key, truth, m)
    spheres = z[:S]
    if scenario.sphere_seen is not None:
        spheres = jnp.where(scenario.sphere_seen[k][:, None], spheres, jnp.nan)
    return controller.Measurements(spheres=spheres, target=z[S])


def _horizon(arr, k, Np):
    """arr[k + 1 : k + 1 + Np] for a traced k."""
    return jax.lax.dynamic_slice_in_dim(arr, k + 1, Np, axis=0)


def desired_horizon(scenario: Scenario, k, Np: int) -> jax.Array | None:
    """The desired path over the horizon after sample k, (Np, 3); None in target mode, where the
    controller predicts the target from its measurements instead."""
    return _horizon(scenario.desired, k, Np) if scenario.mode == "path" else None


def record(scenario: Scenario, params: ArmParams, plant: ArmParams, k, x: jax.Array,
           one_step: jax.Array, state: controller.ControllerState, V: jax.Array,
           info: controller.StepInfo, tracked: jax.Array | None = None) -> Trace:
    """One row of the Trace at sample k: the plant state x (8,) before the move, the controller's
    state after its step, and the predictions one_step (S + 1, 3) made at sample k - 1.
    tracked: the mode as a traced () bool (a padded scene's); None: the scenario's mode."""
    Np = info.target_path.shape[0]
    tracked = scenario.mode == "target" if tracked is None else tracked
    q = x[:4]
    tip = forward_kinematics(params, q)
    obstacles = scenario.obstacles
    truth_s = obstacles.spheres.center[k]  # (S, 3)
    truth_t = scenario.desired[k]
    spheres, target = state.spheres, state.target
    truth_paths = jnp.concatenate([jnp.swapaxes(_horizon(obstacles.spheres.center, k, Np), 0, 1),
                                   _horizon(scenario.desired, k, Np)[None]])  # (S + 1, Np, 3)
    paths = jnp.concatenate([info.sphere_paths, info.target_path[None]])
    # safe norms: a random scene's path starts at the tip, so the first error is exactly 0
    err = safe_norm(paths - truth_paths)  # (S + 1, Np)
    err = jnp.where(nmpc.step_mask(state.config)[None], err, 0.0)  # the horizon: N_p steps
    h_err = jnp.max(err, axis=-1)
    live = jnp.concatenate([obstacles.sphere_mask & (spheres.samples > 0),
                            jnp.reshape(tracked, (1,)) & (target.samples > 0)])
    result = info.solve
    t = jnp.asarray(k, scenario.desired.dtype) * scenario.T
    return Trace(
        t=t, q=q, qd=x[4:], V=V, tip=tip, desired=truth_t,
        spheres=truth_s, predicted_spheres=info.sphere_paths, predicted_target=info.target_path,
        margin=info.obstacles.spheres.radius.T - obstacles.spheres.radius[:, None],
        clearance=clearance(plant, q, obstacles.at(k)),
        tracking_error=safe_norm(tip - truth_t),
        horizon_error=jnp.where(live, h_err, 0.0),
        one_step_error=jnp.where(live & (k > 0), safe_norm(
            one_step - jnp.concatenate([truth_s, truth_t[None]])), 0.0),
        manipulability=manipulability(params, q), cost=result.cost,
        violation=result.violation, warm_violation=result.warm_violation,
        iterations=result.iterations, status=result.status, test=result.test,
        regularised=result.regularised,
        skipped=jnp.concatenate([spheres.skipped, target.skipped[None]]),
        rejected=jnp.concatenate([spheres.rejected, target.rejected[None]]))


def foresight(scenario: Scenario, k, Np: int) -> controller.Foresight:
    """The scene's true sphere centres and target over the horizon after sample k (an
    oracle's, `jaxnmpc.oracle`)."""
    centers = scenario.obstacles.spheres.center
    return controller.Foresight(jnp.swapaxes(_horizon(centers, k, Np), 0, 1),
                                _horizon(scenario.desired, k, Np))


def sample(scenario: Scenario, params: ArmParams, plant: ArmParams, meas: MeasurementNoise,
           x: jax.Array, ctl: controller.ControllerState, key: jax.Array, k,
           tracked: jax.Array | None = None, oracle: bool = False):
    """Everything of sample k but the plant's motion: measure -> controller.step -> record.

    tracked: the mode as a traced () bool, True for a target (a padded scene's); None: the
    scenario's static mode.
    oracle: the controller is given the objects' true future positions (`foresight`) instead
      of predicting them (static).

    Returns:
      (controller state, key, V (4,) to hold over the period, the Trace row).
    """
    key, k_meas = jax.random.split(key)
    z = measure(k_meas, scenario, k, meas)
    one_step = controller.one_step_predictions(ctl)
    Np = ctl.config.Np
    # a padded scene's static mode is "path", so it always passes its path: `tracked` picks
    ctl, V, info = controller.step(ctl, x, z, controller.World.from_scenario(scenario),
                                   desired_horizon(scenario, k, Np), tracked,
                                   foresight(scenario, k, Np) if oracle else None)
    return ctl, key, V, record(scenario, params, plant, k, x, one_step, ctl, V, info, tracked)


def _check_period(scenario: Scenario, config: nmpc.NMPCConfig) -> None:
    """The controller's model must advance by the scene's sampling period (both static, so
    never traced: a sweep of T is one scene and one config per period)."""
    if not np.isclose(scenario.T, config.T, rtol=1e-6, atol=0.0):
        raise ValueError(f"NMPCConfig.T: the controller's sampling period must equal the "
                         f"scenario's T = {scenario.T} s, got {config.T}")


def initial_state(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams,
                  key: jax.Array, predictor_config: predictor.PredictorConfig | None = None
                  ) -> LoopState:
    """The loop's state at t = 0: the scenario's initial pose, a fresh controller."""
    _check_period(scenario, config)
    dtype = jnp.result_type(scenario.desired)
    k_init, k_loop = jax.random.split(key)
    return LoopState(
        x=jnp.concatenate([scenario.q0, scenario.qd0]).astype(dtype),
        controller=controller.init(config, params, predictor_config,
                                   spheres=scenario.obstacles.sphere_count, key=k_init,
                                   boxes=scenario.obstacles.box_count, dtype=dtype),
        key=k_loop)


# --- one program for scenes of either mode and any number of steps up to a length -----------------

class Padded(NamedTuple):
    """A scene in a shape that it shares with scenes of the other mode and of fewer steps, so
    that one compiled `simulate` runs them all. Built by `pad`.

    scenario: the scene's arrays held at their last sample out to the shared length
      (`scenario.steps`); its static mode is "path" for every padded scene, so that both modes
      have one tree structure: `tracked` holds the scene's own.
    tracked: () bool, True for a target scene (measured and predicted), False for a path.
    steps: () int, the scene's own number of steps; the loop skips the steps from it on.
    """

    scenario: Scenario
    tracked: jax.Array
    steps: jax.Array


def pad(scenario: Scenario, steps: int) -> Padded:
    """The scene padded to `steps` >= scenario.steps control steps (see `Padded`)."""
    if not isinstance(steps, (int, np.integer)) or steps < scenario.steps:
        raise ValueError(f"pad: steps must be an int >= the scenario's {scenario.steps}, "
                         f"got {steps!r}")
    extra = steps - scenario.steps

    def hold(a):  # the last sample repeated: finite, and never read by a step that is run
        return jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)])

    seen = None if scenario.sphere_seen is None else hold(scenario.sphere_seen)
    padded = scenario.replace(desired=hold(scenario.desired),
                              obstacles=scenario.obstacles.moved(
                                  hold(scenario.obstacles.spheres.center)), sphere_seen=seen,
                              mode="path", steps=int(steps))
    # one type per leaf whatever built it: a scene sampled from Python floats holds weakly typed
    # arrays, which would key a program of their own
    padded = jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), padded)
    return Padded(padded, jnp.asarray(scenario.mode == "target"),
                  jnp.asarray(scenario.steps, jnp.int32))


def _advance(scenario: Scenario, params: ArmParams, plant: ArmParams, meas: MeasurementNoise,
             tracked: jax.Array | None, state: LoopState, k, plant_substeps: int, oracle: bool):
    """One sample and the plant's motion over the period: (next LoopState, the Trace row).
    `tracked` and `oracle` as for `sample`."""
    ctl, key, V, rec = sample(scenario, params, plant, meas, state.x, state.controller,
                              state.key, k, tracked, oracle)
    x_next = dynamics.discrete_step(plant, state.x, V, scenario.T, plant_substeps)
    return LoopState(x_next, ctl, key), rec


# jitted so that `jax.eval_shape` of it and a padded loop's call share one trace
_advance_jit = jax.jit(_advance, static_argnames=("plant_substeps", "oracle"))


def simulate(scenario: Scenario | Padded, config: nmpc.NMPCConfig, params: ArmParams,
             key: jax.Array, plant_params: ArmParams | None = None,
             predictor_config: predictor.PredictorConfig | None = None,
             measurement: MeasurementNoise | None = None,
             plant_substeps: int = PLANT_SUBSTEPS, remat: bool = False,
             oracle: bool = False) -> Trace:
    """Run the closed loop over the scenario; jit- and vmap-able (over scenarios and configs).

    Each sample: measure (noise, faults) -> `controller.step` -> `dynamics.discrete_step` of the
    plant -> record, in one `lax.scan`.

    Args:
      scenario: the scene, or the scene padded by `pad`: then its mode is a traced flag (the
        target's predictor is updated, and its prediction tracked, under a `lax.cond`) and
        each step from its own step count on is skipped under one, so that scenes of either
        mode and of up to `padded.scenario.steps` steps share one program. Unbatched (or
        batched with the flag and step count shared) a branch costs only the branch taken.
      config: the controller.
      params: the controller's model.
      key: PRNG key (predictor initialisation, measurement noise and faults).
      plant_params: the simulated plant's parameters (default: the model's).
      predictor_config: the obstacle / target predictor (default: the paper's MLP, N = 100).
      measurement: noise and faults of the obstacle and target measurements (default: exact).
      plant_substeps: RK4 substeps of the plant per sampling period (static).
      remat: recompute each step in the backward pass (`jax.checkpoint`) instead of storing its
        intermediates, so reverse-mode memory grows with the steps by the loop state and the
        implicit solves' iterates only (`REMAT_POLICY`).
      oracle: the controller sees the objects' true future positions, not its predictions
        (static; `jaxnmpc.oracle`).

    Returns:
      a Trace of `scenario.steps` rows; of a padded scene, the first `padded.steps` are the
      scene's own (to rounding) and the rest zeros.
    """
    scene, tracked, steps = scenario if isinstance(scenario, Padded) else (scenario, None, None)
    plant = params if plant_params is None else plant_params
    meas = MeasurementNoise() if measurement is None else measurement
    init = initial_state(scene, config, params, key, predictor_config)

    def run(state: LoopState, k):
        return _advance(scene, params, plant, meas, tracked, state, k, plant_substeps, oracle)

    ks = jnp.arange(scene.steps) if steps is None else jnp.arange(scene.steps, dtype=steps.dtype)
    step = run
    if steps is not None:
        # the padded tail: one trace of the step, shared by the branch and its zero rows
        run = functools.partial(_advance_jit, scene, params, plant, meas, tracked,
                                plant_substeps=plant_substeps, oracle=oracle)
        row = jax.eval_shape(run, init, ks[0])[1]

        def skip(state, k):
            return state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), row)

        def step(state, k):
            return jax.lax.cond(k < steps, run, skip, state, k)

    return jax.lax.scan(jax.checkpoint(step, policy=REMAT_POLICY) if remat else step, init,
                        ks)[1]
