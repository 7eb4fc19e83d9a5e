"""What each subcommand does once its arguments are parsed: a call into `paper` (the paper's
experiments), `studies` (the studies beyond it) or `bench`. Imports of the work are deferred to
the command, so that no backend starts before a multi-process run has initialised it."""

from __future__ import annotations

import sys

from jaxnmpc.nmpc import NMPCConfig

__all__ = ["BENCH_EXTRAS", "cmd_bench", "cmd_monte_carlo", "cmd_oracle", "cmd_paper",
           "cmd_predictor", "cmd_sensitivity", "cmd_simulate", "cmd_sweep", "cmd_tune",
           "distributed_settings", "log", "predictor_config", "run"]


def predictor_config(args):
    """The predictor settings of `--predictor` and `--fallback` (docs/predictor.md)."""
    from jaxnmpc.predictor import PredictorConfig

    alpha = getattr(args, "alpha", None)
    return PredictorConfig(method=args.predictor, fallback=args.fallback,
                           **({} if alpha is None else {"miscoverage": alpha}))


def log(msg):
    print(msg, flush=True)


def run(args):
    """The parsed command, in the floating point of its --precision (every command that runs
    the closed loop has one: float64 for those that differentiate, whose float32 loop is
    piecewise at the scale of a finite-difference step, docs/sensitivity.md; float32, the
    library's default, for the others). The setting is this thread's (`jax.enable_x64`) for the
    command's time, so a command called in-process leaves its caller's as it was."""
    _cache_for_unrolled(args)
    if not hasattr(args, "precision"):
        return args.func(args)
    import jax

    with jax.enable_x64(args.precision == "float64"):
        return args.func(args)


def _cache_for_unrolled(args) -> None:
    """Loading an unrolled closed-loop gradient's executable back from the persistent cache
    crashes this jaxlib (a segfault) when XLA's default CPU emitters built it, and loads fine
    when the library's compile options did (docs/cache.md): without them (`jaxnmpc.compiler`,
    `JAXNMPC_XLA_DEFAULTS`), such a run compiles anew. Decided here, after a multi-process
    run has initialised the backend that `compiler.options()` asks."""
    if getattr(args, "differentiation", None) != "unrolled" or args.no_cache:
        return
    from jaxnmpc import cache, compiler

    if not compiler.options():
        cache.disable_compilation_cache()
        log("[cache] off for this run: without the library's compile options the unrolled "
            "gradient is not loaded from the cache (docs/cache.md)")


def cmd_paper(args):
    from jaxnmpc import paper

    paper.run_paper(args.out, Np=args.Np, Nc=args.Nc, seed=args.seed,
                    duration_rectangle=args.duration_rectangle,
                    duration_target=args.duration_target, predictor_steps=args.predictor_steps,
                    animate=not args.no_animation, iterations=args.iterations, log=log)


def cmd_simulate(args):
    if args.plant == "mujoco":
        try:
            import mujoco  # noqa: F401
        except ImportError:
            print("jaxnmpc: error: --plant mujoco needs MuJoCo: pip install 'jaxnmpc[mujoco]'",
                  file=sys.stderr)
            return 2
    from jaxnmpc import paper, scenarios

    scene = (scenarios.rectangle(duration=args.duration) if args.scenario == "rectangle"
             else scenarios.moving_target(duration=args.duration))
    config = NMPCConfig.paper(Np=args.Np, Nc=args.Nc, Q=args.Q, R=args.R, d_safe=args.d_safe,
                              clearance_constraint=0.0 if args.no_clearance_constraint else 1.0,
                              iterations=args.iterations)
    m = paper.run_experiment(args.scenario, scene, config, args.out, seed=args.seed,
                             noise=args.noise, animate=not args.no_animation, progress=log,
                             plant=args.plant, predictor_config=predictor_config(args),
                             figures=not args.no_figures)
    log("\n" + paper.summary({args.scenario: m}))


def cmd_predictor(args):
    from jaxnmpc import paper

    paper.report_predictor(paper.run_predictor(args.out, steps=args.steps), log=log)


def distributed_settings(args):
    from jaxnmpc import distributed

    return distributed.settings(args.coordinator, args.num_processes, args.process_id,
                                args.init_timeout, args.heartbeat_timeout, args.shutdown_timeout)


def _join_distributed(args):
    if getattr(args, "distributed", False):
        import jax

        from jaxnmpc import distributed

        s = distributed_settings(args)
        log(f"[distributed] {s.describe()} joining via {s.coordinator or 'detection'} "
            f"(timeouts: initialization {s.init_timeout} s, heartbeat {s.heartbeat_timeout} s)")
        distributed.initialize(s)
        i, n = distributed.process()
        log(f"[distributed] process {i} of {n} joined; devices: {len(jax.local_devices())} "
            f"here, {len(jax.devices())} in all")


def cmd_sweep(args):
    from jaxnmpc import studies

    _join_distributed(args)
    if args.kind == "weights":
        studies.weights_study(args.out, args.scenario, args.Q, args.R, args.duration, args.chunk,
                              iterations=args.iterations, log=log)
    else:
        studies.horizons_study(args.out, args.scenario, args.pairs, args.duration,
                               args.separate, iterations=args.iterations, log=log)


def cmd_sensitivity(args):
    from jaxnmpc import studies

    studies.sensitivity_study(args.out, args.scenario, args.duration, args.objective, args.check,
                              args.differentiation, args.mode, iterations=args.iterations,
                              log=log)


def cmd_monte_carlo(args):
    from jaxnmpc import studies

    settings = {k: float(v) for k in studies.MARGIN_SETTINGS
                if (v := getattr(args, k)) is not None}
    _join_distributed(args)
    studies.monte_carlo_study(args.out, args.scenes, args.duration, args.seed, args.chunk,
                              predictor_config=predictor_config(args),
                              iterations=args.iterations, motions=args.motions,
                              margin=args.margin, margin_settings=settings, log=log)


def cmd_tune(args):
    from jaxnmpc import studies

    _join_distributed(args)
    studies.tune_study(args.out, args.train, args.held_out, args.duration, args.steps,
                       args.learning_rate, args.differentiation, args.mode,
                       iterations=args.iterations, log=log)


def cmd_oracle(args):
    from jaxnmpc import oracle, studies

    try:
        rungs = oracle.select(args.rungs.split(","))
    except ValueError as e:
        print(f"jaxnmpc: error: --{e}", file=sys.stderr)
        return 2
    _join_distributed(args)
    studies.oracle_study(args.out, args.scenes, args.duration, args.seed, args.duration_rectangle,
                         args.duration_target, rungs, args.chunk, iterations=args.iterations,
                         log=log)
    return 0


BENCH_EXTRAS = ("scipy", "casadi")  # the peers' packages: pip install 'jaxnmpc[bench]'


def cmd_bench(args):
    import importlib.util

    missing = [m for m in BENCH_EXTRAS if importlib.util.find_spec(m) is None]
    if missing:  # said before any work, not as a traceback half-way through
        print(f"jaxnmpc: error: bench compares against peers that need "
              f"{' and '.join(missing)}: pip install 'jaxnmpc[bench]'", file=sys.stderr)
        return 2
    from jaxnmpc import bench

    bench.run(args.out, quick=args.quick, problems=args.problems, batches=args.batches,
              sections=args.sections, log=log, install_acados=args.install_acados)
