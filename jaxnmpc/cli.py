"""Command-line interface: `jaxnmpc paper | simulate | predictor | sweep | sensitivity |
monte-carlo | tune | bench`.

Plotting, timing and file output live here, outside every jitted function.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from jaxnmpc import cache
from jaxnmpc._io import write_json
from jaxnmpc.nmpc import NMPCConfig


def _out_dir(value: str) -> Path:
    path = Path(value)
    try:
        path.mkdir(parents=True, exist_ok=True)
        # a probe of its own: processes of one run may check a shared --out at the same time
        tempfile.TemporaryFile(dir=path).close()
    except OSError as e:
        raise argparse.ArgumentTypeError(f"--out {value}: not writable ({e.strerror})") from e
    return path


def _positive(kind):
    def parse(value):
        try:
            x = kind(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {value!r}") from None
        if not np.isfinite(x) or x <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
        return x

    return parse


SAMPLING_PERIOD = 0.5  # [s] T of every scene the CLI builds
# The defaults of NMPCConfig.paper(), read without building arrays (jax must not start before a
# multi-process run has initialised it).
PAPER_DEFAULTS = {f.name: f.default for f in dataclasses.fields(NMPCConfig)}
SETTINGS = ("Np", "Nc", "T", "Q", "R", "clearance_constraint", "d_safe")


def _duration(value):
    """A run of at least one sampling period: a shorter one has no step to simulate. Shorter
    than a metric's window is accepted; that metric is then null (docs/metrics.md)."""
    x = _positive(float)(value)
    if x < SAMPLING_PERIOD:
        raise argparse.ArgumentTypeError(
            f"must be at least one sampling period ({SAMPLING_PERIOD} s), got {value}")
    return x


def _nonneg_float(value):
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not np.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return x


def _log(msg):
    print(msg, flush=True)


def _cell(m: dict, key: str, scale: float) -> str:
    """One metric for a printed table; a missing one says why (docs/metrics.md)."""
    if key not in m:
        return "-"
    v = m[key]
    if v is not None:
        return f"{v * scale:.2f}" if isinstance(v, float) else str(v)
    if m.get("nonfinite_steps"):
        return "n/a (non-finite run)"
    if key.startswith("capture") or key.endswith("after_capture_m"):
        return "n/a (not captured)"
    if key == "max_nn_horizon_error_after_k40_m":
        return f"n/a (no sample at k >= {m['horizon_error_from_step']})"
    return f"n/a (no sample at t >= {m['transient_s']:g} s)"


# --- the paper's experiments --------------------------------------------------------------------

_CLOSED_LOOPS: dict = {}  # compiled closed loops of this process, by argument signature


def run_experiment(name, scenario, config, out: Path, seed: int = 0, noise: float = 0.0,
                   animate: bool = True, progress=_log, plant: str = "builtin"):
    """Simulate one scene, write its figures and return its metrics.

    plant: "builtin" (`closed_loop.simulate`, one compiled scan) or "mujoco" (MuJoCo integrates
    the arm between samples, `controller.step` decides every T: `mujoco_plant.simulate`).
    """
    import jax
    import jax.numpy as jnp

    from jaxnmpc import closed_loop, plotting
    from jaxnmpc.params import ArmParams

    f32 = lambda tree: jax.tree.map(  # noqa: E731
        lambda x: jnp.asarray(x, jnp.float32) if getattr(x, "dtype", None) == jnp.float64 else x,
        tree)
    params = f32(ArmParams.paper())
    scenario, config = f32(scenario), f32(config)
    meas = closed_loop.Measurement(noise=jnp.float32(noise))
    key = jax.random.PRNGKey(seed)
    args, kwargs = (scenario, config, params, key), {"measurement": meas}
    loaded, trace_s, compile_s = False, 0.0, 0.0
    if plant == "mujoco":
        from jaxnmpc import mujoco_plant

        progress(f"[{name}] compiling the controller ({scenario.steps} steps, "
                 f"Np={config.Np}, Nc={config.Nc}) ...")
        t0 = time.perf_counter()
        sample = mujoco_plant.compile_sample(scenario, config, params, key, measurement=meas)
        compile_s = time.perf_counter() - t0
        progress(f"[{name}] compiled in {compile_s:.1f} s; running (mujoco plant) ...")
        t0 = time.perf_counter()
        trace = mujoco_plant.simulate(scenario, config, params, key, measurement=meas,
                                      sample=sample)
    else:
        # one compiled closed loop per argument structure and shapes: a second run of the same
        # shapes in this process (other weights, noise or seed) neither retraces nor recompiles
        signature = (jax.tree.structure((args, kwargs)),
                     tuple(jax.typeof(x) for x in jax.tree.leaves((args, kwargs))))
        if signature in _CLOSED_LOOPS:
            run = _CLOSED_LOOPS[signature]
            progress(f"[{name}] the closed loop ({scenario.steps} steps) is already compiled")
        else:
            progress(f"[{name}] compiling the closed loop ({scenario.steps} steps, "
                     f"Np={config.Np}, Nc={config.Nc}) ...")
            t0 = time.perf_counter()
            lowered = jax.jit(closed_loop.simulate).lower(*args, **kwargs)
            trace_s = time.perf_counter() - t0
            with cache.watch() as w:  # the compilation alone: XLA's, or a load from the cache
                run = _CLOSED_LOOPS[signature] = lowered.compile()
            loaded, compile_s = w.loaded, trace_s + w.seconds
            progress(f"[{name}] traced in {trace_s:.1f} s, {w.describe()}; running ...")
        t0 = time.perf_counter()
        trace = jax.block_until_ready(run(*args, **kwargs))
    run_s = time.perf_counter() - t0
    progress(f"[{name}] ran {scenario.duration:g} s of simulated time in {run_s:.2f} s")
    trace = jax.tree.map(np.asarray, trace)
    if not all(np.all(np.isfinite(x)) for x in jax.tree.leaves(trace)
               if np.issubdtype(x.dtype, np.floating)):
        progress(f"[{name}] WARNING: non-finite values in the trace")
    wall = {"plant": plant, "compile_s": compile_s, "trace_s": trace_s,
            "loaded_from_cache": loaded, "run_s": run_s,
            "wall_ms_per_closed_loop_step": 1e3 * run_s / scenario.steps}
    m = closed_loop.metrics(trace, config, scenario.mode, wall=wall, T=float(scenario.T))
    write_json(out / f"{name}_metrics.json", m)
    progress(f"[{name}] writing figures ...")
    label = "rectangle path" if scenario.mode == "path" else "moving target"
    plotting.scene(out / f"{name}_scene.png", scenario, trace, params,
                   f"{label}: scene, desired and actual paths")
    plotting.coordinates(out / f"{name}_obstacle_coordinates.png", trace.t, trace.spheres[:, 0],
                         "moving obstacle, eq. (9)")
    if scenario.mode == "target":
        plotting.coordinates(out / f"{name}_target_coordinates.png", trace.t, trace.desired,
                             "moving target, eq. (10)")
    plotting.tracking(out / f"{name}_tracking.png", trace, f"{label}: desired vs actual")
    plotting.avoidance(out / f"{name}_clearance.png", trace, float(config.d_safe),
                       f"{label}: obstacle avoidance")
    plotting.predictions(out / f"{name}_nn_obstacle.png", trace, scenario, 0,
                         f"{label}: NN prediction of the moving obstacle")
    if scenario.mode == "target":
        plotting.predictions(out / f"{name}_nn_target.png", trace, scenario,
                             scenario.sphere_radius.shape[0],
                             f"{label}: NN prediction of the target")
    plotting.joints(out / f"{name}_joints.png", trace, config, f"{label}: joints")
    plotting.manipulability(out / f"{name}_manipulability.png", trace,
                            f"{label}: distance to singularity")
    if animate:
        progress(f"[{name}] writing the animation ...")
        plotting.animate(out / f"{name}.gif", scenario, trace, params, label)
    return m


def _summary(results: dict) -> str:
    rows = [("", *results)]
    keys = [("RMS tracking error after 10 s [mm]", "rms_tracking_error_m", 1e3),
            ("max tracking error after 10 s [mm]", "max_tracking_error_m", 1e3),
            ("min true clearance [mm]", "min_clearance_m", 1e3),
            ("steps in collision", "collision_steps", 1),
            ("capture time [s]", "capture_time_s", 1),
            ("max NN horizon error after k=40 [mm]", "max_nn_horizon_error_after_k40_m", 1e3),
            ("max |qd| / bound", None, None), ("max |V| [V]", None, None),
            ("min manipulability", "min_manipulability", 1),
            ("ms per closed-loop step", "wall_ms_per_closed_loop_step", 1),
            ("compile [s]", "compile_s", 1)]
    for label, key, scale in keys:
        row = [label]
        for m in results.values():
            if key is None and label.startswith("max |qd|"):
                ratio = np.divide(np.asarray(m["max_joint_speed_rad_s"], float),
                                  m["joint_speed_bound_rad_s"])
                row.append(f"{np.max(ratio):.3f}" if np.isfinite(ratio).all() else "n/a")
            elif key is None:
                v = np.asarray(m["max_voltage_V"], float)
                row.append(f"{np.max(v):.2f}" if np.isfinite(v).all() else "n/a")
            else:
                row.append(_cell(m, key, scale))
        rows.append(tuple(row))
    width = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, width, strict=True)) for r in rows)


def _settings(config) -> dict:
    """The controller settings a metrics file records."""
    return {name: float(getattr(config, name)) if name not in ("Np", "Nc")
            else getattr(config, name) for name in SETTINGS}


def cmd_paper(args):
    from jaxnmpc import scenarios

    out = args.out
    t0 = time.perf_counter()
    results = {}
    config = NMPCConfig.paper(Np=args.Np, Nc=args.Nc)
    scenes = {"rectangle": scenarios.rectangle(duration=args.duration_rectangle),
              "moving_target": scenarios.moving_target(duration=args.duration_target)}
    for name, scene in scenes.items():
        results[name] = run_experiment(name, scene, config, out, seed=args.seed,
                                       animate=not args.no_animation)
    _log("[predictor] Figs. 8-9: predictor accuracy and training time ...")
    results_pred = run_predictor(out, steps=args.predictor_steps)
    write_json(out / "metrics.json", {"experiments": results, "predictor": results_pred,
                                      "settings": {**_settings(config), "window": 100}})
    _log("\n" + _summary(results))
    _log(f"\nwrote {out}/ in {time.perf_counter() - t0:.0f} s")


def cmd_simulate(args):
    from jaxnmpc import scenarios

    if args.plant == "mujoco":
        try:
            import mujoco  # noqa: F401
        except ImportError:
            print("jaxnmpc: error: --plant mujoco needs MuJoCo: pip install 'jaxnmpc[mujoco]'",
                  file=sys.stderr)
            return 2

    scene = (scenarios.rectangle(duration=args.duration) if args.scenario == "rectangle"
             else scenarios.moving_target(duration=args.duration))
    config = NMPCConfig.paper(Np=args.Np, Nc=args.Nc, Q=args.Q, R=args.R, d_safe=args.d_safe,
                              clearance_constraint=0.0 if args.no_clearance_constraint else 1.0)
    m = run_experiment(args.scenario, scene, config, args.out, seed=args.seed, noise=args.noise,
                       animate=not args.no_animation, plant=args.plant)
    _log("\n" + _summary({args.scenario: m}))


# --- the predictor experiment (Figs. 8-9) ---------------------------------------------------------

def run_predictor(out: Path, steps: int = 200, horizon: int = 5, window: int = 100):
    """NN (this project's scaling and the paper's plain form) against constant-velocity and
    constant-acceleration extrapolation on motions (9) and (10); training time per sample."""
    import jax
    import jax.numpy as jnp

    from jaxnmpc import closed_loop, plotting
    from jaxnmpc import predictor as pr
    from jaxnmpc.scenarios import paper_obstacle, paper_target

    T = 0.5
    t = jnp.arange(steps + horizon + 1) * T
    motions = {"obstacle_eq9": paper_obstacle, "target_eq10": paper_target}
    kinds = {"NN (increment scaling)": pr.PredictorConfig(window=window),
             "NN (paper's plain form)": pr.PredictorConfig(window=window, scaling="plain"),
             "constant velocity": pr.PredictorConfig(kind="cv"),
             "constant acceleration": pr.PredictorConfig(kind="ca")}
    results = {}
    for mname, fn in motions.items():
        path = jax.vmap(fn)(t).astype(jnp.float32)
        errs, times, preds = {}, {}, {}
        for kname, cfg in kinds.items():
            update = jax.jit(pr.update)
            predict = jax.jit(pr.predict, static_argnums=1)
            s = pr.init(cfg, jax.random.PRNGKey(0), jnp.float32)
            jax.block_until_ready(update(s, path[0]))  # compile
            e, ms, p = [], [], []
            for k in range(steps):
                t0 = time.perf_counter()
                s = jax.block_until_ready(update(s, path[k]))
                ms.append(1e3 * (time.perf_counter() - t0))
                ph = np.asarray(predict(s, horizon))
                p.append(ph)
                e.append(float(np.max(np.linalg.norm(ph - np.asarray(path[k + 1:k + 1 + horizon]),
                                                     axis=1))))
            errs[kname], times[kname], preds[kname] = np.array(e), np.array(ms), np.array(p)
        after = slice(closed_loop.HORIZON_ERROR_FROM_STEP, None)  # empty for a short run
        results[mname] = {k: {"horizon_error_from_step": closed_loop.HORIZON_ERROR_FROM_STEP,
                              "max_horizon_error_after_k40_m": _reduce(np.max, v[after]),
                              "median_horizon_error_after_k40_m": _reduce(np.median, v[after]),
                              "median_update_ms": float(np.median(times[k]))}
                          for k, v in errs.items()}
        _predictor_figure(out / f"predictor_{mname}.png", np.asarray(path), preds, errs, horizon,
                          T, f"predictions of {mname.replace('_', ' ')}")
        plotting.training_time(out / f"predictor_{mname}_training_time.png",
                               [times[k] for k in kinds if k.startswith("NN")],
                               [k for k in kinds if k.startswith("NN")],
                               f"training time per sample, {mname.replace('_', ' ')} "
                               f"(N = {window})")
    write_json(out / "predictor.json", results)
    return results


def _reduce(f, x) -> float | None:
    """f(x) as a float; None for an empty window or a non-finite value."""
    from jaxnmpc.closed_loop import finite_or_none

    return finite_or_none(f(x)) if np.size(x) else None


def _predictor_figure(path, truth, preds, errs, horizon, T, title):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    nn = "NN (increment scaling)"
    steps = len(preds[nn])
    for ax, k in zip(axes[:2], (min(4, steps - 1), min(40, steps - 1)), strict=True):
        tk = (k + 1 + np.arange(horizon)) * T
        for i, name in enumerate("xyz"):
            ax.plot(tk, truth[k + 1:k + 1 + horizon, i], "-", color=f"C{i}", label=f"{name} true")
            ax.plot(tk, preds[nn][k, :, i], "o--", color=f"C{i}", label=f"{name} NN")
        ax.set_title(f"NN prediction at k = {k}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("position [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    for name, e in errs.items():
        axes[2].semilogy(np.arange(len(e)), np.maximum(e, 1e-7), label=name)
    axes[2].set_xlabel("sample k")
    axes[2].set_ylabel("max error over the horizon [m]")
    axes[2].legend(fontsize=7)
    axes[2].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_predictor(args):
    results = run_predictor(args.out, steps=args.steps)
    for motion, rows in results.items():
        _log(f"\n{motion}: max 5-step error after k = 40")
        for name, r in rows.items():
            e = r["max_horizon_error_after_k40_m"]
            err = (f"{1e3 * e:8.2f} mm" if e is not None
                   else f"n/a (no sample at k >= {r['horizon_error_from_step']})")
            _log(f"  {name:26s} {err}   update {r['median_update_ms']:.3f} ms")


# --- studies (jaxnmpc.studies) -------------------------------------------------------------------

def _floats(value):
    try:
        xs = [float(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {value!r}") from None
    if not xs or not all(np.isfinite(x) and x >= 0 for x in xs):
        raise argparse.ArgumentTypeError(f"expected finite numbers >= 0, got {value!r}")
    return xs


def _ints(value):
    try:
        xs = [int(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {value!r}") from None
    if not all(x >= 1 for x in xs):
        raise argparse.ArgumentTypeError(f"expected ints >= 1, got {value!r}")
    return xs


def _sections(value):
    from jaxnmpc.bench import SECTIONS

    names = tuple(v.strip() for v in value.split(","))
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown sections {unknown}; expected {SECTIONS}")
    return names


def _pairs(value):
    try:
        pairs = [tuple(int(x) for x in p.split(":")) for p in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected Np:Nc,Np:Nc,..., got {value!r}") from None
    for p in pairs:
        if len(p) != 2 or p[0] < 1 or not 1 <= p[1] <= p[0]:
            raise argparse.ArgumentTypeError(f"each pair needs 1 <= Nc <= Np, got {p}")
    return pairs


def _distributed_settings(args):
    from jaxnmpc import distributed

    return distributed.settings(args.coordinator, args.num_processes, args.process_id,
                                args.init_timeout, args.heartbeat_timeout, args.shutdown_timeout)


def _distributed(args):
    if getattr(args, "distributed", False):
        import jax

        from jaxnmpc import distributed

        s = _distributed_settings(args)
        _log(f"[distributed] {s.describe()} joining via {s.coordinator or 'detection'} "
             f"(timeouts: initialization {s.init_timeout} s, heartbeat {s.heartbeat_timeout} s)")
        distributed.initialize(s)
        i, n = distributed.process()
        _log(f"[distributed] process {i} of {n} joined; devices: {len(jax.local_devices())} "
             f"here, {len(jax.devices())} in all")


def _distributed_flags(p):
    """--distributed and how to join; each flag falls back to its environment variable."""
    from jaxnmpc.distributed import ENV, Settings

    p.add_argument("--distributed", action="store_true",
                   help="join a multi-process run (jax.distributed) first; docs/scaling.md")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help=f"process 0's address (default ${ENV['coordinator']} or detected)")
    p.add_argument("--num-processes", type=_positive(int), default=None,
                   help=f"default ${ENV['num_processes']} or detected")
    p.add_argument("--process-id", type=int, default=None,
                   help=f"0..N-1 (default ${ENV['process_id']} or detected)")
    for name in ("init", "heartbeat", "shutdown"):
        p.add_argument(f"--{name}-timeout", type=_positive(int), default=None, metavar="S",
                       help=f"seconds (default ${ENV[name + '_timeout']} or "
                            f"{getattr(Settings, name + '_timeout')})")


def cmd_sweep(args):
    from jaxnmpc import studies

    _distributed(args)
    if args.kind == "weights":
        studies.weights(args.out, args.scenario, args.Q, args.R, args.duration, args.chunk,
                        log=_log)
    else:
        studies.horizons(args.out, args.scenario, args.pairs, args.duration, log=_log)


def cmd_sensitivity(args):
    from jaxnmpc import studies

    studies.sensitivity(args.out, args.scenario, args.duration, args.objective, log=_log)


def cmd_monte_carlo(args):
    from jaxnmpc import studies

    _distributed(args)
    studies.monte_carlo(args.out, args.scenes, args.duration, args.seed, args.chunk, log=_log)


def cmd_tune(args):
    from jaxnmpc import studies

    _distributed(args)
    studies.tune(args.out, args.train, args.held_out, args.duration, args.steps,
                 args.learning_rate, log=_log)


def cmd_bench(args):
    from jaxnmpc import bench

    bench.run(args.out, quick=args.quick, problems=args.problems, batches=args.batches,
                  sections=args.sections, log=_log)


# --- entry point --------------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line saying what is wrong, exit status 2, no traceback."""
        self.exit(2, f"{self.prog}: error: {message}\n")


_NO_CACHE_HELP = "do not use the persistent compilation cache (docs/cache.md)"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxnmpc", description=__doc__.splitlines()[0])
    p.add_argument("--no-cache", action="store_true", help=_NO_CACHE_HELP)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    paper = sub.add_parser("paper", help="reproduce both experiments of the paper (Figs. 4-16)")
    paper.add_argument("--out", type=_out_dir, default=Path("paper_out"))
    paper.add_argument("--Np", type=_positive(int), default=5)
    paper.add_argument("--Nc", type=_positive(int), default=2)
    paper.add_argument("--seed", type=int, default=0)
    paper.add_argument("--duration-rectangle", type=_duration, default=90.0)
    paper.add_argument("--duration-target", type=_duration, default=60.0)
    paper.add_argument("--predictor-steps", type=_positive(int), default=200)
    paper.add_argument("--no-animation", action="store_true")
    paper.set_defaults(func=cmd_paper)

    sim = sub.add_parser("simulate", help="run one closed-loop scene")
    sim.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    sim.add_argument("--Np", type=_positive(int), default=5)
    sim.add_argument("--Nc", type=_positive(int), default=2)
    sim.add_argument("--Q", type=_nonneg_float, default=PAPER_DEFAULTS["Q"])
    sim.add_argument("--R", type=_nonneg_float, default=PAPER_DEFAULTS["R"])
    sim.add_argument("--d-safe", type=_nonneg_float, default=PAPER_DEFAULTS["d_safe"])
    sim.add_argument("--no-clearance-constraint", action="store_true")
    sim.add_argument("--noise", type=_nonneg_float, default=0.0, help="measurement noise std [m]")
    sim.add_argument("--duration", type=_duration, default=60.0)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", type=_out_dir, default=Path("out"))
    sim.add_argument("--no-animation", action="store_true")
    sim.add_argument("--plant", choices=("builtin", "mujoco"), default="builtin",
                     help="what integrates the arm: the built-in RK4 plant, or MuJoCo (needs the "
                          "mujoco extra)")
    sim.set_defaults(func=cmd_simulate)

    prd = sub.add_parser("predictor", help="predictor accuracy and training time (Figs. 8-9)")
    prd.add_argument("--steps", type=_positive(int), default=200)
    prd.add_argument("--out", type=_out_dir, default=Path("out"))
    prd.set_defaults(func=cmd_predictor)

    swp = sub.add_parser("sweep", help="closed-loop sweep over weights (Q x R) or horizons")
    swp.add_argument("kind", choices=("weights", "horizons"))
    swp.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    swp.add_argument("--Q", type=_floats, default=None, help="comma-separated Q values")
    swp.add_argument("--R", type=_floats, default=None, help="comma-separated R values")
    swp.add_argument("--pairs", type=_pairs, default=None, help="Np:Nc,... (horizons)")
    swp.add_argument("--duration", type=_duration, default=None)
    swp.add_argument("--chunk", type=_positive(int), default=None, help="points per call")
    _distributed_flags(swp)
    swp.add_argument("--out", type=_out_dir, default=Path("out"))
    swp.set_defaults(func=cmd_sweep)

    sen = sub.add_parser("sensitivity", help="closed-loop derivatives and elasticities")
    sen.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    sen.add_argument("--objective", default="tracking",
                     choices=("tracking", "soft_min_clearance", "effort", "safe_tracking"))
    sen.add_argument("--duration", type=_duration, default=20.0)
    sen.add_argument("--out", type=_out_dir, default=Path("out"))
    sen.set_defaults(func=cmd_sensitivity)

    mc = sub.add_parser("monte-carlo", help="closed loop on random scenes")
    mc.add_argument("--scenes", type=_positive(int), default=256)
    mc.add_argument("--duration", type=_duration, default=30.0)
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument("--chunk", type=_positive(int), default=None)
    _distributed_flags(mc)
    mc.add_argument("--out", type=_out_dir, default=Path("out"))
    mc.set_defaults(func=cmd_monte_carlo)

    tun = sub.add_parser("tune", help="tune log Q, log R by Adam on random scenes")
    tun.add_argument("--train", type=_positive(int), default=8)
    tun.add_argument("--held-out", type=_positive(int), default=8)
    tun.add_argument("--duration", type=_duration, default=20.0)
    tun.add_argument("--steps", type=_positive(int), default=10)
    tun.add_argument("--learning-rate", type=_positive(float), default=0.15)
    _distributed_flags(tun)
    tun.add_argument("--out", type=_out_dir, default=Path("out"))
    tun.set_defaults(func=cmd_tune)

    ben = sub.add_parser("bench", help="jaxnmpc against CasADi SQP (also compiled to C), "
                                       "IPOPT and SciPy SLSQP")
    ben.add_argument("--quick", action="store_true", help="a few problems, small batches")
    ben.add_argument("--problems", type=_positive(int), default=None)
    ben.add_argument("--batches", type=_ints, default=None, help="jaxnmpc batch sizes, 1,16,...")
    ben.add_argument("--sections", type=_sections, default=None,
                     help="comma-separated: compare, loop, throughput, predictor, growth, "
                          "scaleout "
                          "(default: all, or the quick set)")
    ben.add_argument("--out", type=_out_dir, default=Path("benchmarks"))
    ben.set_defaults(func=cmd_bench)
    for command in sub.choices.values():
        # accepted after the command too; SUPPRESS keeps an absent one from resetting the above
        command.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS,
                             help=_NO_CACHE_HELP)
    return p


def _enable_cache() -> None:
    """The persistent compilation cache, on unless --no-cache; a directory it cannot use is
    one line on stderr, and the run goes on compiling."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", cache.CacheWarning)
        cache.enable_compilation_cache()
    for w in caught:
        if issubclass(w.category, cache.CacheWarning):
            print(f"jaxnmpc: warning: {w.message}", file=sys.stderr, flush=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "Nc", 1) > getattr(args, "Np", 1):
        print(f"jaxnmpc: error: --Nc {args.Nc} must be <= --Np {args.Np}", file=sys.stderr)
        return 2
    if args.no_cache:
        cache.disable_compilation_cache()
    else:
        _enable_cache()
    if getattr(args, "distributed", False):
        from jaxnmpc import distributed

        try:
            s = _distributed_settings(args)
        except distributed.DistributedError as e:
            print(f"jaxnmpc: error: {e}", file=sys.stderr)
            return 2
        if not distributed.is_worker():  # the runtime's failures abort: watch from outside
            return distributed.supervise(sys.argv[1:] if argv is None else argv, s)
        distributed.run_worker(lambda: args.func(args))
        return 0
    return args.func(args) or 0


if __name__ == "__main__":
    sys.exit(main())
