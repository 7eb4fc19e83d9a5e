"""The same 3-point Q sweep of the 30-s rectangle on this process's devices (force several with
XLA_FLAGS=--xla_force_host_platform_device_count=4): the tip paths go to an .npz, so that runs on
1 and 4 devices can be compared (experiments/roundoff.py, docs/controller.md).

    python experiments/roundoff_devices.py OUT.npz [--x64]
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from jaxnmpc import metrics, scenarios, sweep
from jaxnmpc.nmpc import NMPCConfig

Q_POINTS = (0.5, 1.0, 2.0)

if __name__ == "__main__":
    jax.config.update("jax_enable_x64", "--x64" in sys.argv)
    scene = scenarios.rectangle(duration=30.0)
    config = NMPCConfig.paper()
    traces, timing = sweep.sweep(scene, config, {"Q": np.asarray(Q_POINTS)})
    rms = [metrics.summary(jax.tree.map(lambda x, i=i: x[i], traces), config, "path",
                           T=scene.T)["rms_tracking_error_m"] for i in range(len(Q_POINTS))]
    print(f"devices {timing.devices}: RMS [mm] {np.round(1e3 * np.asarray(rms), 2).tolist()}, "
          f"run {timing.run_s:.1f} s, compile {timing.compile_s:.1f} s")
    np.savez(sys.argv[1], tip=np.asarray(traces.tip), rms=np.asarray(rms))
