"""jaxnmpc: neuro-predictive NMPC of a 4-DOF redundant manipulator, in pure JAX.

The names a user needs, from one import (`import jaxnmpc as jn`):

    config, params = jn.NMPCConfig.paper(), jn.ArmParams.paper()
    scene = jn.scenarios.rectangle(duration=20.0)
    trace = jn.simulate(scene, config, params, jax.random.PRNGKey(0))  # jit, vmap, grad
    jn.metrics.summary(trace, config, "path")["rms_tracking_error_m"]

Settings and state: `NMPCConfig` (the controller), `ArmParams` (the arm), `PredictorConfig` (the
online MLP), `Scenario` and `Obstacles` (a scene and what it holds). Functions: `simulate` (one
closed-loop run), `solve` (one NMPC problem). Modules: `controller` (`init` / `step`, for any
plant), `scenarios` (the paper's scenes and random ones), `metrics`, `sweep` (grids and Monte
Carlo batches), `sensitivity` (closed-loop derivatives), `tune` (gradient-based weight tuning).
Every module of the package stays importable as `jaxnmpc.<module>`; each name here is loaded on
first use, so `import jaxnmpc` stays light. The map of the modules: docs/architecture.md.
"""

import importlib

__version__ = "0.1.0"

# name -> (module, attribute or None for the module itself)
_EXPORTS = {
    "ArmParams": ("jaxnmpc.params", "ArmParams"),
    "NMPCConfig": ("jaxnmpc.nmpc", "NMPCConfig"),
    "PredictorConfig": ("jaxnmpc.predictor", "PredictorConfig"),
    "Scenario": ("jaxnmpc.scenarios", "Scenario"),
    "Obstacles": ("jaxnmpc.geometry", "Obstacles"),
    "simulate": ("jaxnmpc.closed_loop", "simulate"),
    "solve": ("jaxnmpc.solver", "solve"),
    "enable_compilation_cache": ("jaxnmpc.cache", "enable_compilation_cache"),
    "controller": ("jaxnmpc.controller", None),
    "scenarios": ("jaxnmpc.scenarios", None),
    "metrics": ("jaxnmpc.metrics", None),
    "sweep": ("jaxnmpc.sweep", None),
    "sensitivity": ("jaxnmpc.sensitivity", None),
    "tune": ("jaxnmpc.tune", None),
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxnmpc' has no attribute {name!r}")
    module, attribute = _EXPORTS[name]
    value = importlib.import_module(module)
    return value if attribute is None else getattr(value, attribute)


def __dir__():
    return sorted(set(globals()) | set(__all__))
