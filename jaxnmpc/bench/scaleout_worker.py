"""One Monte-Carlo batch on this process's devices, printed as a RESULT line of JSON.

Run by `scaling.scale_out` in a subprocess per device count (the host device count is fixed
when JAX starts): python -m jaxnmpc.bench.scaleout_worker BATCH DURATION_S
"""

from __future__ import annotations

import json
import sys

from jaxnmpc import scenarios, sweep
from jaxnmpc.nmpc import NMPCConfig

__all__ = ["main"]


def main(argv: list[str]) -> None:
    batch, duration = int(argv[0]), float(argv[1])
    scenes, _, _ = scenarios.random_scenes(0, batch, duration=duration)
    _, first = sweep.monte_carlo(scenes, NMPCConfig.paper())
    _, again = sweep.monte_carlo(scenes, NMPCConfig.paper())  # compiled: the run alone
    print("RESULT" + json.dumps(dict(devices=again.devices, compile_s=first.compile_s,
                                     run_s=again.run_s)))


if __name__ == "__main__":
    main(sys.argv[1:])
