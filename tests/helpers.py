"""What several test files share: strict-JSON checks of the commands' output files, stacking
problems into a batch, the solver's derivative against central differences, and a count of
compiled programs."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import closed_loop, compiler, nmpc, predictor, solver
from jaxnmpc.geometry import Box
from jaxnmpc.kinematics import forward_kinematics
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

P = ArmParams.paper()


def optimised_options() -> dict:
    """The library's compile options at XLA's default optimisation level, as a user's program
    is compiled (tests/conftest.py compiles the rest of the suite unoptimised)."""
    return {**compiler.options(), "xla_backend_optimization_level": 2}


def optimised(fn):
    """`fn` jitted with `optimised_options()`: for tests that compare two programs to the bit
    or run long."""
    return jax.jit(fn, compiler_options=optimised_options())


def strict(text: str):
    """json.loads that refuses NaN and +-Infinity (which Python's json accepts by default)."""
    def refuse(name):
        raise ValueError(f"non-finite JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def finite_or_null(tree, where="") -> None:
    """Assert every float in a JSON tree finite (None is JSON's null, allowed)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            finite_or_null(v, f"{where}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            finite_or_null(v, f"{where}[{i}]")
    elif isinstance(tree, float):
        assert math.isfinite(tree), where


# a velocity bound tightened until it binds on the random problems
TIGHT = dict(qd_min=(-0.05, -0.05, -0.3, -0.3), qd_max=(0.05, 0.05, 0.3, 0.3))

# jitted once: called eagerly, every solve would compile its SQP loop again (~10 s each)
jit_solve = compiler.jit(solver.solve)
predict = compiler.jit(nmpc.predict)


def solve(config, params, x0, desired, obstacles, warm=None):
    """`solver.solve` with the warm start always given (a cold one as the `initial_guess` that
    `solve` takes without one): one compiled program serves cold and warm solves."""
    warm = (solver.initial_guess(config, x0.dtype, pairs=nmpc.pair_count(obstacles))
            if warm is None else warm)
    return jit_solve(config, params, x0, desired, obstacles, warm)


def compiled_programs(jitted) -> int:
    """How many programs a jitted function holds (jax exposes this count only privately)."""
    return jitted._cache_size()


def stack(items):
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


W = jnp.asarray(np.random.default_rng(7).normal(size=(2, 4)))


def _with_value(config, Q, x0, d, o):
    """(optimal cost, W . U*), and as aux the same with the solve's `regularised` flag: the
    second value tests the solution's own derivative, which the optimal cost's hides wherever
    no constraint is active (envelope theorem)."""
    res = solver.solve(config.replace(Q=Q), P, x0, d, o)
    value = jnp.stack([res.cost, jnp.sum(W * res.U)])
    return value, (value, res.regularised)


# one program for every gradient test of one config structure: the derivative and, as its aux,
# the value that the finite differences call (a second program would compile the solve again)
jacobian_and_value = compiler.jit(jax.jacfwd(_with_value, argnums=(1, 2), has_aux=True))


def _value(config, Q, x0, d, o):
    return jacobian_and_value(config, Q, x0, d, o)[1][0]


def gradient_check(config, x0, d, o, rtol, eps=1e-5):
    """Derivatives of the optimum in Q and x0 against central differences of the solve. The
    solve leaves ~1e-8 V (free problems) to ~1e-6 V (active bounds) of noise in U: eps is
    chosen large enough that the differences do not see it."""
    Q = jnp.asarray(1.0)
    (dQ, dx), _ = jacobian_and_value(config, Q, x0, d, o)
    fd = (_value(config, Q + eps, x0, d, o) - _value(config, Q - eps, x0, d, o)) / (2 * eps)
    np.testing.assert_allclose(dQ, fd, rtol=rtol, atol=1e-7)
    for i in (0, 2, 5):
        e = jnp.zeros(8).at[i].set(eps)
        fd = (_value(config, Q, x0 + e, d, o) - _value(config, Q, x0 - e, d, o)) / (2 * eps)
        np.testing.assert_allclose(dx[:, i], fd, rtol=rtol, atol=1e-7)




# --- one closed loop for the closed-loop and sweep tests: a straight line past a sphere ---------
LINE_Q0 = (0.0, 0.7, -1.6, 0.6)
LINE_START = np.asarray(forward_kinematics(P, jnp.asarray(LINE_Q0)))
LINE_VELOCITY = np.array([0.0, 0.03, 0.0])  # 3 cm/s sideways
LINE_DURATION = 10.0  # every scene run by `simulate` has these shapes: one compile serves them all
LOOP_CONFIG = nmpc.NMPCConfig.paper()
LOOP_PREDICTOR = predictor.PredictorConfig(window=20)
CLEAN = closed_loop.MeasurementNoise()


LINE_BOX = Box(np.array([-0.6, -0.6, -0.6]), np.full(3, 0.05))  # far away: the scene's one box


def line_path(t):
    """The desired tip position at t [s]: the line from the tip's start."""
    return jnp.asarray(LINE_START) + t * jnp.asarray(LINE_VELOCITY)


def line_scene(offset=0.0) -> Scenario:
    """The line, with a static 5 cm sphere on it at t = 5 s (raised by `offset` [m])."""
    centre = LINE_START + 5.0 * LINE_VELOCITY + np.array([0.0, 0.0, offset])
    return Scenario.from_functions(
        q0=LINE_Q0, duration=LINE_DURATION, desired=line_path,
        spheres=[(lambda t: jnp.asarray(centre) + 0.0 * t, 0.05)], boxes=[LINE_BOX])


# (scenario, config, key, measurement) -> Trace: one jitted function shared by the test files, so
# that its program is compiled once per process (and loaded from the suite's cache elsewhere)
simulate = compiler.jit(lambda s, config, key, m: closed_loop.simulate(
    s, config, P, key, predictor_config=LOOP_PREDICTOR, measurement=m))


def finite(trace) -> bool:
    """Every floating leaf of a Trace finite."""
    return all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(trace)
               if jnp.issubdtype(x.dtype, jnp.floating))


def synthetic_trace(K, T=0.5, S=1, Np=5, dp=None, horizon_error=None):
    """A Trace of K sampling instants with known values (no simulation)."""
    r = np.random.default_rng(K)
    t = np.arange(K) * T
    dp = r.uniform(0.01, 0.3, K) if dp is None else np.asarray(dp, float)
    h = r.uniform(0.0, 0.05, (K, S + 1)) if horizon_error is None else horizon_error
    fields = dict(
        t=t, q=r.normal(size=(K, 4)), qd=r.normal(size=(K, 4)) * 0.1,
        V=r.uniform(-20, 20, (K, 4)), tip=r.normal(size=(K, 3)), desired=r.normal(size=(K, 3)),
        spheres=r.normal(size=(K, S, 3)), predicted_spheres=r.normal(size=(K, S, Np, 3)),
        margin=np.zeros((K, S, Np)),
        predicted_target=r.normal(size=(K, Np, 3)), clearance=r.uniform(0.01, 0.2, K),
        tracking_error=dp,
        horizon_error=h, one_step_error=h, manipulability=r.uniform(0.01, 0.1, K),
        cost=r.uniform(size=K), violation=r.uniform(0, 1e-4, K),
        warm_violation=r.uniform(0, 1e-4, K),
        iterations=np.full(K, 3), status=np.full(K, solver.CONVERGED, np.int32),
        test=np.full(K, solver.SMALL_DECREASE, np.int32),
        regularised=np.zeros(K, bool),
        skipped=np.zeros((K, S + 1), int), rejected=np.zeros((K, S + 1), int))
    return closed_loop.Trace(**fields)


# --- the closed-loop derivatives' settings: test_sensitivity and test_tune share their programs
# a converged solve: finite differences see the solution, not an iteration budget's rounding
DERIVATIVE_CONFIG = nmpc.NMPCConfig.paper(clearance_constraint=0.0, iterations=60, tol=1e-14,
                                          decrease_tol=1e-14)
DERIVATIVE_PREDICTOR = predictor.PredictorConfig(window=10)
