"""The benchmark's problems and their referee.

Two sets of the closed-loop kind (1 sphere, 1 box, the paper's horizons): the problems a
closed-loop rectangle run posed (`loop.run` collects them), and random ones from the generator
the tests use (`scenarios.random_problem`). The referee judges every solver's answer in float64 by
`nmpc.py`'s own cost and constraints.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import compiler, geometry, nmpc, scenarios
from jaxnmpc.params import ArmParams

__all__ = ["casadi_problem", "f32", "f64", "FEASIBLE", "Problems", "random_problems", "referee"]

FEASIBLE = 1e-3  # [rad/s or m] largest violation that counts as feasible

class Problems(NamedTuple):
    """n NMPC problems, stacked."""

    x0: jax.Array  # (n, 8) states
    desired: jax.Array  # (n, Np, 3) the path ahead [m]
    obstacles: geometry.Obstacles  # sphere centres (n, Np, S, 3), every other leaf with a leading n

    def __len__(self) -> int:
        return self.x0.shape[0]

    def at(self, i) -> tuple:
        """Problem i as (x0, desired, obstacles), the arguments of `solver.solve`."""
        return self.x0[i], self.desired[i], jax.tree.map(lambda x: x[i], self.obstacles)

    def take(self, idx) -> Problems:
        return jax.tree.map(lambda x: x[idx], self)


def f32(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                        if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x, tree)


def f64(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64)
                        if np.issubdtype(np.asarray(x).dtype, np.floating) else np.asarray(x),
                        tree)


def random_problems(n: int, seed0: int = 10_000) -> Problems:
    """n random problems (seeds seed0 ...: apart from the tests' seeds), float32."""
    items = [scenarios.random_problem(seed0 + i) for i in range(n)]
    return f32(Problems(*jax.tree.map(lambda *x: jnp.stack(x), *items)))


def casadi_problem(problems: Problems, i):
    """Problem i as `casadi_reference.Problem` (float64, live slots only)."""
    from jaxnmpc.bench.casadi_reference import Problem

    x0, desired, o = f64(problems.at(i))
    s, k = np.asarray(o.sphere_mask), np.asarray(o.box_mask)
    radius = np.asarray(o.spheres.radius)
    if radius.ndim == 2:  # a radius per horizon step; the CasADi model holds one per sphere
        if not np.all(radius == radius[:1]):
            raise ValueError("obstacles.spheres.radius: varies over the horizon (a prediction "
                             "margin), which the CasADi model does not take")
        radius = radius[0]
    live = o.moved(np.asarray(o.spheres.center)[:, s], radius[s]).replace_stacked(
        sphere_mask=s[s], boxes=jax.tree.map(lambda x: np.asarray(x)[k], o.boxes), box_mask=k[k])
    return Problem(x0=x0, desired=desired, obstacles=live)


def referee(config: nmpc.NMPCConfig):
    """judge(U (Nc, 4), x0, desired, obstacles) -> (cost, max violation) in float64 by
    `nmpc.py`: the one judge of every solver. Call under `jax.enable_x64`."""
    params = f64(ArmParams.paper())
    cfg = f64(config)

    @compiler.jit
    def judge(U, x0, desired, obstacles):
        pred = nmpc.predict(cfg, params, U, x0, desired, obstacles)
        return (nmpc.prediction_cost(cfg, pred, U),
                jnp.max(jnp.maximum(nmpc.constraints(cfg, pred), 0.0)))

    return judge
