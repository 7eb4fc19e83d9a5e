"""Weight tuning (jaxnmpc/tune.py): one Adam step lowers the training objective, and the tuned,
preset and grid-best weights are all judged on held-out scenes. The settings are
tests/test_sensitivity.py's (tests/helpers.py), and this file runs in that file's test worker
(conftest.py), so that its compiled objective and gradient serve here too.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import DERIVATIVE_CONFIG as CONFIG
from helpers import DERIVATIVE_PREDICTOR as PCFG
from helpers import P

from jaxnmpc import scenarios, sensitivity
from jaxnmpc.tune import tune, weighted

KEY = jax.random.PRNGKey(0)


def test_tune_takes_a_descent_step_and_reports_baselines():
    train = scenarios.random_scenes(0, 1, duration=2.0)
    held_out = scenarios.random_scenes(1, 1, duration=2.0)
    out = tune(train, held_out, CONFIG, P, KEY, steps=1, learning_rate=0.05,
               grid=(np.array([0.5, 2.0]), np.array([0.05])), predictor_config=PCFG)
    h = out["history"]
    assert h[1]["train"] < h[0]["train"] and h[1]["accepted"]
    # the step changes Q / R only (Q R held), the one direction the loop depends on
    np.testing.assert_allclose(h[1]["Q"] * h[1]["R"], h[0]["Q"] * h[0]["R"], rtol=1e-9)
    assert all(x["dropped_scenes"] == 0 and 0 < x["stationary"] <= 1 for x in h)
    assert h[1]["Q"] != h[0]["Q"] and h[1]["R"] != h[0]["R"]
    for k in ("tuned", "preset", "grid_best"):
        assert np.isfinite(out[k]["held_out"])
    assert out["grid_best"]["Q"] in (0.5, 2.0)
    # the damping rides with Q, in the preset's proportion
    for k in ("tuned", "preset", "grid_best"):
        np.testing.assert_allclose(out[k]["self_motion_weight"] / out[k]["Q"],
                                   float(CONFIG.self_motion_weight / CONFIG.Q), rtol=1e-12)


def test_the_loop_depends_on_the_weights_through_their_ratio():
    """The tuner's premise: scaling Q and R together, the self-motion damping riding with Q
    (`tune.weighted`), moves no solve (float64, bit for bit up to round-off), and changing
    their ratio does; with the damping's weight held, the scale matters too."""
    scenes, obstacle, phase = scenarios.random_scenes(0, 1, duration=2.0)

    def objective(cfg):
        return sensitivity.evaluate(scenes, cfg, P, KEY, "safe_tracking", obstacle=obstacle,
                                    phase=phase, predictor_config=PCFG)

    base = objective(weighted(CONFIG, 1.0, 0.05))
    np.testing.assert_allclose(objective(weighted(CONFIG, 3.0, 0.15)), base, rtol=1e-9)
    assert abs(float(objective(weighted(CONFIG, 1.0, 0.2))[0]) - float(base[0])) > 1e-6
    held = CONFIG.replace(Q=jnp.asarray(3.0), R=jnp.asarray(0.15))
    assert abs(float(objective(held)[0]) - float(base[0])) > 1e-6


def test_weights_that_cannot_be_tuned_in_log_space_are_refused():
    scenes = scenarios.random_scenes(0, 1, duration=1.0)
    for field in ("Q", "R"):
        with pytest.raises(ValueError, match="config.Q, config.R"):
            tune(scenes, scenes, CONFIG.replace(**{field: jnp.zeros((), CONFIG.Q.dtype)}), P,
                 KEY, steps=0)
