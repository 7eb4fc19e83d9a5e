"""The controller on a plant of your own: here an arm whose links are 20% heavier than the
controller's model believes, integrated finely, with noisy sphere measurements.

    python examples/own_plant.py            # the 30-s rectangle
    JAXNMPC_EXAMPLE_SECONDS=2 python examples/own_plant.py

Replace `plant_step` with your simulator or robot: it takes the state (q, qd) (8,) and the
voltages V (4,) to hold over one sampling period T, and returns the next state.
"""

import os

import jax
import jax.numpy as jnp
import numpy as np

import jaxnmpc as jn
from jaxnmpc import dynamics
from jaxnmpc.kinematics import forward_kinematics

SECONDS = float(os.environ.get("JAXNMPC_EXAMPLE_SECONDS", 30.0))
NOISE = 0.002  # [m] standard deviation of each measured sphere coordinate


def main():
    config, model = jn.NMPCConfig.paper(), jn.ArmParams.paper()
    plant = model.replace(masses=1.2 * model.masses)  # what the controller does not know
    scene = jn.scenarios.rectangle(duration=SECONDS)

    @jax.jit
    def plant_step(x, V):
        return dynamics.discrete_step(plant, x, V, scene.T, 20)

    state = jn.controller.init(config, model, spheres=1, boxes=1, key=jax.random.PRNGKey(0))
    world, step = jn.controller.World.from_scenario(scene), jax.jit(jn.controller.step)
    rng = np.random.default_rng(0)
    x = jnp.concatenate([scene.q0, scene.qd0])
    errors, certified = [], []
    for k in range(scene.steps):
        z = scene.obstacles.spheres.center[k] + NOISE * rng.normal(size=(1, 3))
        state, V, info = step(state, x, jn.controller.Measurements(spheres=z), world,
                              scene.desired[k + 1: k + 1 + config.Np])
        x = plant_step(x, V)
        tip = forward_kinematics(plant, x[:4])
        errors.append(float(jnp.linalg.norm(tip - scene.desired[k + 1])))
        certified.append(bool(info.solve.converged))
    rms = np.sqrt(np.mean(np.square(errors)))
    print(f"{scene.steps} samples: RMS tracking {1e3 * rms:.1f} mm, "
          f"{100 * np.mean(certified):.1f}% of the solves certified")


if __name__ == "__main__":
    main()
