"""The paper's two scenes at several traced `NMPCConfig` overrides, one compiled closed loop
(docs/nmpc.md, "Damping the self-motion"): RMS tracking after 10 s, capture time, certified
share, least true clearance and iterations per solve.

    python experiments/paper_scenes_study.py [float32|float64] \\
        ['[{"self_motion_weight": 0.0}, {"self_motion_weight": 0.05}]']
"""

import json
import sys

import jax


def main(precision="float64", variants='[{}]'):
    jax.config.update("jax_enable_x64", precision == "float64")
    import jax.numpy as jnp
    import numpy as np

    from jaxnmpc import closed_loop, metrics, scenarios
    from jaxnmpc.nmpc import NMPCConfig
    from jaxnmpc.params import ArmParams

    params = ArmParams.paper()
    run = jax.jit(closed_loop.simulate)
    for name, scene in (("moving_target", scenarios.moving_target()),
                        ("rectangle", scenarios.rectangle())):
        for overrides in json.loads(variants):
            config = NMPCConfig.paper(**{k: jnp.asarray(v, jnp.result_type(float))
                                         for k, v in overrides.items()})
            trace = jax.tree.map(np.asarray, run(scene, config, params, jax.random.PRNGKey(0)))
            m = metrics.summary(trace, config, scene.mode, T=scene.T)
            capture = m.get("capture_time_s")
            print(f"{precision} {name} {overrides}: RMS after 10 s "
                  f"{1e3 * m['rms_tracking_error_m']:.2f} mm, capture "
                  f"{'-' if capture is None else f'{capture:.1f} s'}, certified "
                  f"{100 * m['converged_fraction']:.1f}%, least clearance "
                  f"{1e3 * m['min_clearance_m']:.2f} mm, {m['mean_iterations']:.2f} iterations",
                  flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:])
