"""Closed-loop derivatives near the preset: random scenes x a grid of Q and R perturbations (one
ulp of the precision, 1e-6 and 1e-3 relative), counting the non-finite derivatives.

    python experiments/nan_family.py [--precision float32|float64]
                                     [--differentiation implicit|unrolled] [--scenes 8]
                                     [--mode auto|forward|reverse]

The reproducer of the tuner's NaN was scene 1 of `random_scenes(1, 8, 20.0)` at R one float32
ulp under 0.05 (docs/sensitivity.md). One compiled gradient serves every grid point (Q and R are
traced); prints one JSON line per point and a summary.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--precision", choices=("float32", "float64"), default="float32")
    ap.add_argument("--differentiation", choices=("implicit", "unrolled"), default="implicit")
    ap.add_argument("--mode", choices=("auto", "forward", "reverse"), default="auto")
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--duration", type=float, default=20.0)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", args.precision == "float64")
    from jaxnmpc import scenarios, sensitivity
    from jaxnmpc.nmpc import NMPCConfig
    from jaxnmpc.params import ArmParams

    dtype = np.dtype(args.precision)
    scenes, eq9, phase = scenarios.random_scenes(1, args.scenes, args.duration)
    params = ArmParams.paper()
    key = jax.random.PRNGKey(0)

    def around(x):
        x = dtype.type(x)
        return [x, np.nextafter(x, dtype.type(np.inf)), np.nextafter(x, dtype.type(-np.inf)),
                x * dtype.type(1 + 1e-6), x * dtype.type(1 - 1e-6),
                x * dtype.type(1 + 1e-3), x * dtype.type(1 - 1e-3)]

    rows, t0 = [], time.perf_counter()
    for Q in around(1.0)[:3]:
        for R in around(0.05):
            config = NMPCConfig.paper(Q=float(Q), R=float(R),
                                      differentiation=args.differentiation).astype(dtype)
            t = time.perf_counter()
            J, grads, diagnostics = sensitivity.value_and_grad(
                scenes, config, params, key, "safe_tracking", ("Q", "R"), obstacle=eq9,
                phase=phase, mode=args.mode)
            g = np.stack([np.asarray(grads["Q"]), np.asarray(grads["R"])], axis=1)  # (n, 2)
            row = dict(Q=float(Q), R=float(R), seconds=round(time.perf_counter() - t, 2),
                       nonfinite=int(np.sum(~np.isfinite(g))), values=int(g.size),
                       nonfinite_J=int(np.sum(~np.isfinite(J))),
                       stationary=float(np.mean(diagnostics.stationary)),
                       regularised=int(np.sum(diagnostics.regularised)),
                       dQ=np.asarray(grads["Q"]).round(4).tolist(),
                       dR=np.asarray(grads["R"]).round(4).tolist())
            rows.append(row)
            print(json.dumps(row), flush=True)
    bad = sum(r["nonfinite"] for r in rows)
    total = sum(r["values"] for r in rows)
    dQ = np.array([r["dQ"] for r in rows])
    dR = np.array([r["dR"] for r in rows])
    print(json.dumps(dict(precision=args.precision, differentiation=args.differentiation,
                          mode=args.mode,
                          points=len(rows), scenes=args.scenes, nonfinite=bad, derivatives=total,
                          first_point_with_compile_s=rows[0]["seconds"],
                          wall_s=round(time.perf_counter() - t0, 1),
                          # spread of each scene's derivative over the 21 nearby points
                          dQ_range_per_scene=np.ptp(dQ, axis=0).round(4).tolist(),
                          dR_range_per_scene=np.ptp(dR, axis=0).round(4).tolist())), flush=True)


if __name__ == "__main__":
    main()
