"""The machine and the versions a benchmark ran with."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess

import jax
import numpy as np

__all__ = ["load", "machine"]


def _cpu() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                        cpu)
    except OSError:
        return cpu


def _c_compiler() -> str | None:
    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        return None
    out = subprocess.run([cc, "--version"], capture_output=True, text=True)
    return out.stdout.splitlines()[0] if out.returncode == 0 and out.stdout else cc


def load() -> float | None:
    """The 1-minute load average (None where the OS does not say): other work on the machine."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def machine() -> dict:
    """CPU, cores, JAX backend and devices, library versions, the C compiler, the load."""
    import scipy

    versions = {"jax": jax.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
                "python": platform.python_version()}
    try:
        import casadi

        versions["casadi"] = casadi.__version__
    except ImportError:
        pass
    return {"cpu": _cpu(), "cores": os.cpu_count(), "backend": jax.default_backend(),
            "devices": len(jax.devices()), "c_compiler": _c_compiler(), "load_1min": load(),
            **versions}
