"""Tune log Q, log R by Adam on random scenes, with closed-loop gradients, judged on held-out
scenes.

    python examples/tune_weights.py          # 4 + 4 random 20-s scenes, 5 steps
    JAXNMPC_EXAMPLE_SECONDS=2 python examples/tune_weights.py
"""

import os

import jaxnmpc as jn

SECONDS = float(os.environ.get("JAXNMPC_EXAMPLE_SECONDS", 20.0))


def main():
    train = jn.scenarios.random_scenes(1, 4, SECONDS)
    held_out = jn.scenarios.random_scenes(2, 4, SECONDS)
    result = jn.tune.tune(train, held_out, jn.NMPCConfig.paper(), steps=5 if SECONDS >= 10 else 1,
                          grid=([1.0], [0.05]), progress=print)
    tuned, preset = result["tuned"], result["preset"]
    print(f"tuned Q = {tuned['Q']:.3g}, R = {tuned['R']:.3g}: held-out objective "
          f"{tuned['held_out']:.4g} against the preset's {preset['held_out']:.4g}")


if __name__ == "__main__":
    main()
