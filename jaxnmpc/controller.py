"""The neuro-NMPC controller of the paper's Fig. 3, one sample at a time, for any plant.

`init` builds the controller's state; `step` takes the plant's state and this sample's
measurements and returns the voltages to hold over the next period. Both are pure: `step` jits,
vmaps (one instance here, batch outside) and differentiates. The built-in plant
(`closed_loop.simulate`), MuJoCo (`mujoco_plant`) and a user's own robot all call the same
`step`. Usage and the handling of missing measurements: docs/controller.md.

    state = init(config, params, spheres=S, key=key)
    state, V, info = step(state, x, Measurements(spheres=z), world, desired=path)

`step` runs three named stages, as MuJoCo MJX's `forward.step` does:
    perceive           update each object's online predictor with its measurement
    horizon_obstacles  predict the objects over N_p; the obstacles and the target path of the solve
    decide             the NMPC solve, warm-started from the previous sample's
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnmpc import nmpc, predictor, solver
from jaxnmpc.geometry import MOVING_LINKS, Obstacles
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams

__all__ = ["ControllerState", "decide", "Foresight", "horizon_obstacles", "init", "Measurements",
           "one_step_predictions", "perceive", "step", "StepInfo", "World"]


class ControllerState(NamedTuple):
    """What the controller carries from one sample to the next.

    `config` and `params` travel inside the state (as a predictor's config does), so a jitted
    `step` takes the state alone; `state._replace(config=...)` retunes a traced weight without
    recompiling.
    """

    config: nmpc.NMPCConfig  # the NMPC (static Np, Nc, iteration counts; traced weights)
    params: ArmParams  # the controller's model of the arm
    spheres: predictor.PredictorState  # one per sphere slot: every leaf has a leading (S,)
    target: predictor.PredictorState  # the target's predictor (left untouched when a path is given)
    solve: solver.SolveResult  # the previous sample's solve, U (Nc, 4): the warm start


class Measurements(NamedTuple):
    """This sample's measurements [m]; a row of NaN (or inf) means missing.

    spheres: (S, 3) measured sphere centres, one row per slot of the state.
    target: (3,) measured target position; used only when `step` gets no desired path (target
      mode), and may then not be None.
    """

    spheres: jax.Array
    target: jax.Array | None = None


class Foresight(NamedTuple):
    """The objects' true positions over the horizon, given to an oracle controller in place of
    its predictors' (`jaxnmpc.oracle`: what the predictor costs is measured against it).

    spheres: (S, Np, 3) true sphere centres at t_k+1 .. t_k+Np [m].
    target: (Np, 3) the true target at t_k+1 .. t_k+Np [m]; tracked in target mode.
    """

    spheres: jax.Array
    target: jax.Array


class World(NamedTuple):
    """What the controller knows of the scene besides the measurements (constant or slowly
    changing; traced, so a new scene of the same shapes does not recompile).

    obstacles: the scene's `Obstacles` (S sphere slots, K boxes): the radii, the masks (False
      for an empty slot) and the static boxes are read; the sphere centres are the
      measurements' and predictions', so any (S, 3) or (L, S, 3) array there is left unread.
    """

    obstacles: Obstacles

    @classmethod
    def from_scenario(cls, scenario) -> World:
        """The obstacles of a `scenarios.Scenario`."""
        return cls(scenario.obstacles)


class StepInfo(NamedTuple):
    """What one `step` decided and why (for logging, plots and metrics)."""

    solve: solver.SolveResult  # this sample's solve; V = solve.U[0]
    sphere_paths: jax.Array  # (S, Np, 3) predicted sphere centres at t_k+1 .. t_k+Np
    target_path: jax.Array  # (Np, 3) the path the solve tracked (predicted target or desired)
    obstacles: Obstacles  # the solve's obstacles: sphere centres (Np, S, 3) over the horizon


def init(config: nmpc.NMPCConfig, params: ArmParams,
         predictor_config: predictor.PredictorConfig | None = None, *, spheres: int,
         key: jax.Array, boxes: int = 0, dtype=None) -> ControllerState:
    """A fresh controller: untrained predictors, a zero-voltage warm start.

    Args:
      config: the NMPC.
      params: the controller's model of the arm.
      predictor_config: the obstacle / target predictor (default: the paper's MLP, N = 100).
      spheres: S, the number of sphere slots (static; the measurements' rows).
      key: PRNG key of the predictors' initial weights (split into S + 1).
      boxes: K, the number of box slots of the `World` that `step` will get (static: the
        solve's clearance bound has one row per link and obstacle slot).
      dtype: float dtype of the state (default: JAX's default float).

    Whether the target is tracked or a path followed is decided per call of `step` (a path
    given or not), so `init` needs no mode: the target's predictor is always there.
    """
    for name, count in (("spheres", spheres), ("boxes", boxes)):
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"init: {name} must be an int >= 0, got {count!r}")
    dtype = dtype or jnp.result_type(float)
    pcfg = predictor.PredictorConfig() if predictor_config is None else predictor_config
    if pcfg.error_horizon < config.Np:  # each sphere scores the N_p lead times of its margin
        pcfg = pcfg.replace(error_horizon=config.Np)
    keys = jax.random.split(key, spheres + 1)
    return ControllerState(
        config=config, params=params,
        spheres=jax.vmap(lambda k: predictor.init(pcfg, k, dtype))(keys[:spheres]),
        target=predictor.init(pcfg, keys[spheres], dtype),
        solve=solver.initial_guess(config, dtype,
                                   pairs=MOVING_LINKS * (spheres + boxes)))


# --- the stages of one step ---------------------------------------------------------------------

def one_step_predictions(state: ControllerState) -> jax.Array:
    """Each object's prediction of this sample made at the previous one, (S + 1, 3): spheres,
    then the target. Call it before `step` to score the predictors against the truth."""
    return jnp.concatenate([jax.vmap(predictor.one_step)(state.spheres),
                            predictor.one_step(state.target)[None]])


def perceive(state: ControllerState, measurements: Measurements,
             tracked: bool | jax.Array) -> ControllerState:
    """Update each sphere's predictor, and the target's when it is tracked, with this sample's
    measurement. A missing (NaN) or outlying one is skipped by the predictor.

    tracked: a Python bool (static), or a traced () bool: a branch (`lax.cond`), so that the
    target's update costs nothing in path mode unless a batch mixes the modes."""
    spheres = jax.vmap(predictor.update)(state.spheres, measurements.spheres)
    if isinstance(tracked, bool):
        target = predictor.update(state.target, measurements.target) if tracked else state.target
    else:
        target = jax.lax.cond(tracked, predictor.update, lambda s, _: s, state.target,
                              measurements.target)
    return state._replace(spheres=spheres, target=target)


def horizon_obstacles(state: ControllerState, x: jax.Array, world: World,
                      desired: jax.Array | None, foresight: Foresight | None = None
                      ) -> tuple[jax.Array, jax.Array, Obstacles]:
    """The predicted objects over the horizon, as the solve sees them; with `foresight`, the
    true ones (every slot of the world's mask, no margin).

    An object not measured even once has no position to predict from (its predictor would say
    the origin): a sphere is left out of the problem, and the arm holds its tip instead of
    chasing an unseen target (docs/controller.md).

    With `config.prediction_margin` on, sphere s at horizon step j is grown by a bound on its
    predictor's lead-j error (capped at `config.margin_cap`): the recent maximum e_j, or the
    conformal bound q_j (`config.margin_rule`), so the clearance bound holds on the true
    sphere whenever the prediction is within it (docs/nmpc.md, docs/conformal.md). Over its
    first `config.reach_steps` steps, and over every step while it is unseen, a sphere is held
    at its last measurement and grown by its reach (`predictor.reach`, uncapped; at
    `config.obstacle_speed` until its own speed is measured) instead.

    Returns:
      (sphere_paths (S, Np, 3), target_path (Np, 3), obstacles with centres (Np, S, 3) and
      radii (Np, S)).
    """
    cfg = state.config
    Np = cfg.Np
    L = state.spheres.error.shape[-1]
    if L < Np:
        raise ValueError(f"PredictorConfig.error_horizon: the spheres' predictors score {L} lead "
                         f"times, the NMPC needs N_p = {Np} (build the state with controller.init)")
    if foresight is not None:
        sphere_paths, seen = foresight.spheres, True
        target_path = foresight.target if desired is None else desired
        margin = jnp.zeros(sphere_paths.shape[:2], sphere_paths.dtype)
    else:
        sphere_paths = jax.vmap(lambda s: predictor.predict(s, Np))(state.spheres)
        if desired is None:
            tip = forward_kinematics(state.params, x[:4])
            target_path = jnp.where(state.target.samples > 0,
                                    predictor.predict(state.target, Np),
                                    jnp.broadcast_to(tip, (Np, 3)))
        else:
            target_path = desired
        seen = state.spheres.samples > 0
        bound = state.spheres.quantile if cfg.margin_rule == "conformal" else state.spheres.error
        margin = cfg.prediction_margin * jnp.minimum(bound[:, :Np], cfg.margin_cap)
        # Without a forecast, a sphere is within its reach of its last measurement: the ball
        # of (unseen + j) times the largest step per sample it was measured at, or at the
        # prior speed until a step is measured (uncapped: no forecast bounds a turn). With the
        # margin on, a sphere unseen since then is held there and grown by its reach over the
        # whole horizon, a seen one over its first `reach_steps` steps: the next samples'
        # bound then holds against any motion no faster than that, however it turns
        # (docs/conformal.md, "An unseen sphere, and the near steps of every sphere").
        lead = jnp.arange(1, Np + 1, dtype=margin.dtype)
        held_steps = (((state.spheres.unseen > 0)[:, None] | (lead <= cfg.reach_steps)[None, :])
                      & (cfg.prediction_margin > 0))  # (S, Np)
        reach = jax.vmap(lambda s: predictor.reach(s, Np, cfg.obstacle_speed * cfg.T))(
            state.spheres)  # (S, Np)
        held = jnp.broadcast_to(state.spheres.last_measured[:, None, :], sphere_paths.shape)
        sphere_paths = jnp.where(held_steps[..., None], held, sphere_paths)
        margin = jnp.where(held_steps, cfg.prediction_margin * reach, margin)
    known = world.obstacles
    horizon = known.over_horizon(jnp.swapaxes(sphere_paths, 0, 1),
                                 known.spheres.radius[None, :] + margin.T)
    obstacles = horizon.replace_stacked(sphere_mask=known.sphere_mask & seen)
    return sphere_paths, target_path, obstacles


def decide(state: ControllerState, x: jax.Array, target_path: jax.Array,
           obstacles: Obstacles) -> solver.SolveResult:
    """The NMPC solve from the plant state x (8,), warm-started from the previous sample's."""
    return solver.solve(state.config, state.params, x, target_path, obstacles, state.solve)


def _check(state: ControllerState, x, measurements: Measurements, world: World, desired,
           track, foresight):
    S = state.spheres.samples.shape[0]
    Np = state.config.Np
    pairs = state.solve.multipliers.shape[-1] - nmpc.VELOCITY_ROWS
    known = world.obstacles
    if pairs != nmpc.pair_count(known):
        raise ValueError(f"World.obstacles.box_mask: {known.box_count} box slots, but the state "
                         f"was built for {pairs // MOVING_LINKS - S} (controller.init(boxes=...))")
    shapes = [("x", x, (8,)), ("Measurements.spheres", measurements.spheres, (S, 3)),
              ("World.obstacles.spheres.radius", known.spheres.radius, (S,)),
              ("World.obstacles.sphere_mask", known.sphere_mask, (S,))]
    if track is not None:
        if desired is None:
            raise ValueError("desired: required with track (the path followed when track is "
                             "False)")
        shapes.append(("track", track, ()))
    if desired is None or track is not None:
        if measurements.target is None:
            raise ValueError("Measurements.target: required when the target may be tracked (no "
                             "desired path, or track given); pass NaN for a missing measurement")
        shapes.append(("Measurements.target", measurements.target, (3,)))
    if desired is not None:
        shapes.append(("desired", desired, (Np, 3)))
    if foresight is not None:
        shapes += [("Foresight.spheres", foresight.spheres, (S, Np, 3)),
                   ("Foresight.target", foresight.target, (Np, 3))]
    for name, value, shape in shapes:
        if jnp.shape(value) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {jnp.shape(value)}")


def step(state: ControllerState, x: jax.Array, measurements: Measurements, world: World,
         desired: jax.Array | None = None, track: jax.Array | None = None,
         foresight: Foresight | None = None) -> tuple[ControllerState, jax.Array, StepInfo]:
    """One sample of the controller: perceive -> horizon obstacles -> decide -> first move.

    Args:
      state: from `init` or the previous `step`.
      x: (8,) the plant's state (q [rad], qd [rad/s]) at this sample.
      measurements: this sample's sphere centres (and target), NaN for missing.
      world: sphere radii and masks, static boxes.
      desired: (Np, 3) the path at t_k+1 .. t_k+Np (path mode); None to track the measured target
        instead (target mode, static: the two modes compile apart).
      track: a traced () bool that picks the mode at run time, with `desired` given: True tracks
        the measured target exactly as `desired=None` does, False follows `desired`. One
        compiled step then serves both modes (docs/controller.md). None: the mode is static,
        set by `desired`.
      foresight: the objects' true future positions (an oracle, `jaxnmpc.oracle`): the solve
        sees them instead of the predictions, and the predictors are left untrained.

    Returns:
      (next state, V (4,) the voltages to hold over [t_k, t_k+1) [V], StepInfo). V is always
      finite: a solve that fails falls back on the shifted previous plan (`info.solve.fallback`).
    """
    _check(state, x, measurements, world, desired, track, foresight)
    tracked = desired is None if track is None else jnp.asarray(track)
    if foresight is None:
        state = perceive(state, measurements, tracked)
    sphere_paths, target_path, obstacles = horizon_obstacles(
        state, x, world, desired if track is None else None, foresight)
    if track is not None:  # the target's prediction (target mode) or the given path
        target_path = jnp.where(tracked, target_path, desired)
    result = decide(state, x, target_path, obstacles)
    return (state._replace(solve=result), result.U[0],
            StepInfo(result, sphere_paths, target_path, obstacles))
