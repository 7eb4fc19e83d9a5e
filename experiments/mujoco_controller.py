"""Your own plant: the controller against MuJoCo, stepped by hand. Replace MuJoCo's state, its
mj_step and the scene's sphere positions by your robot's state, its actuation and your sensor."""

import jax
import jax.numpy as jnp
import mujoco

from jaxnmpc import compiler, controller, mujoco_plant, scenarios
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import ArmParams


def main():
    params, config = ArmParams.paper(), NMPCConfig.paper()
    scene = scenarios.rectangle(duration=30.0)
    model = mujoco.MjModel.from_xml_path(str(mujoco_plant.ARM_ASSET))
    data = mujoco.MjData(model)
    data.qpos[:] = scene.q0
    ctl = controller.init(config, params, spheres=1, boxes=1, key=jax.random.PRNGKey(0))
    world, step = controller.World.from_scenario(scene), compiler.jit(controller.step)
    for k in range(scene.steps):
        x = jnp.concatenate([data.qpos, data.qvel])  # the plant's state (q, qd)
        z = controller.Measurements(spheres=scene.obstacles.spheres.center[k])  # NaN where not seen
        ctl, V, info = step(ctl, x, z, world, scene.desired[k + 1: k + 1 + config.Np])
        data.ctrl[:] = V  # held over T = 0.5 s: 250 MuJoCo steps of 2 ms
        mujoco.mj_step(model, data, nstep=250)
    mujoco.mj_forward(model, data)  # positions of the final state
    tip = data.site("tip").xpos
    print(f"after {scene.duration:.0f} s: tip {tip.round(3)}, desired "
          f"{scene.desired[scene.steps].round(3)}, last solve converged: "
          f"{bool(info.solve.converged)}")


if __name__ == "__main__":
    main()
