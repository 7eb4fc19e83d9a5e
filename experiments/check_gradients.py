"""`sensitivity.check` on random 20-s scenes that no test contains (float64, the paper preset;
implicit derivatives of solves run to their KKT point, as `jaxnmpc sensitivity` takes them, or
unrolled ones of the preset's solves): per scene, the stationary fraction, how many of the 108
parameters are smooth at relative steps 1e-3 and 1e-4, and on how many of those the gradient
agrees (docs/sensitivity.md). Printed and written to experiments/out/check_gradients.json.

    python experiments/check_gradients.py [--scenes 2] [--seed 7] [--differentiation unrolled]
"""

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # before any array is made

import numpy as np  # noqa: E402

from jaxnmpc import scenarios, sensitivity, studies  # noqa: E402
from jaxnmpc.output import write_json  # noqa: E402
from jaxnmpc.params import ArmParams  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--differentiation", choices=("implicit", "unrolled"), default="implicit")
    args = ap.parse_args()
    scenes, eq9, phase = scenarios.random_scenes(args.seed, args.scenes, 20.0)
    config = studies.derivative_config(args.differentiation)  # as the command makes it
    out = []
    for i in range(args.scenes):
        t0 = time.perf_counter()
        r = sensitivity.check(jax.tree.map(lambda x, i=i: x[i], scenes), config,
                              ArmParams.paper(), jax.random.PRNGKey(0), "tracking",
                              sensitivity.GROUPS, obstacle_params=eq9[i],
                              obstacle_phase=float(phase[i]))
        smooth = [x for x in r.rows if x["smooth"]]
        within = sum(x["derivative"] is not None  # None: not finite (derivative_rows)
                     and abs(x["derivative"] - x["fd_1e-04"]) <= 0.01 * abs(x["fd_1e-04"])
                     for x in smooth)
        out.append({"scene": i, "value": r.value, "stationary": r.stationary,
                    **sensitivity.check_summary(r.rows), "within_1_percent": int(within),
                    "seconds": time.perf_counter() - t0})
        print(out[-1], flush=True)
    path = Path(__file__).parent / "out"
    path.mkdir(exist_ok=True)
    write_json(path / "check_gradients.json", {"seed": args.seed,
                                               "differentiation": args.differentiation,
                                               "scenes": out,
                                               "agree_share": float(np.mean(
                                                   [s["smooth_and_agrees"] / s["smooth"]
                                                    for s in out]))})


if __name__ == "__main__":
    main()
