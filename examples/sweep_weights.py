"""A Q x R grid of the rectangle run in one vmapped program, and its trade-off as a figure.

    python examples/sweep_weights.py [OUT.png]    # the 90-s rectangle, 4 x 4 points
    JAXNMPC_EXAMPLE_SECONDS=2 python examples/sweep_weights.py
"""

import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxnmpc as jn  # noqa: E402

SECONDS = float(os.environ.get("JAXNMPC_EXAMPLE_SECONDS", 90.0))


def main(out="sweep_weights.png"):
    config = jn.NMPCConfig.paper()
    scene = jn.scenarios.rectangle(duration=SECONDS)
    points = jn.sweep.grid(Q=[0.5, 1.0, 2.0, 4.0], R=[0.01, 0.02, 0.05, 0.1])
    traces, timing = jn.sweep.sweep(scene, config, points)
    transient = min(10.0, SECONDS / 2)
    rows = jn.sweep.metric_rows(traces, config, "path", points, transient=transient,
                                T=scene.T)
    rms = np.array([r["rms_tracking_error_m"] for r in rows], float)
    clearance = np.array([r["min_clearance_m"] for r in rows], float)
    print(f"{len(rows)} points: compiled in {timing.compile_s:.1f} s, run {timing.run_s:.1f} s; "
          f"best RMS {1e3 * np.nanmin(rms):.1f} mm, least clearance {1e3 * clearance.min():.1f} mm")
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(1e3 * rms, 1e3 * clearance, c=np.log(points["Q"] / points["R"]))
    ax.set(xlabel=f"RMS tracking after {transient:g} s [mm]", ylabel="least true clearance [mm]")
    fig.savefig(out, dpi=120, bbox_inches="tight")


if __name__ == "__main__":
    main(*sys.argv[1:])
