"""Command-line interface: `jaxnmpc paper | simulate | predictor | sweep | sensitivity |
monte-carlo | tune | oracle | bench`.

The parser, its argument types and the dispatch; the work is done in `paper` (the paper's
experiments), `studies` (the studies beyond it) and `bench`. JAX is imported with the parser,
but no backend starts (no array is made) until a command runs, after a multi-process run has
initialised it.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from jaxnmpc import cache
from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import SAMPLING_PERIOD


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


# The defaults of NMPCConfig.paper(), read without building arrays (jax must not start before a
# multi-process run has initialised it).
PAPER_DEFAULTS = {f.name: f.default for f in dataclasses.fields(NMPCConfig)}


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


def _predictor(args):
    """The predictor settings of `--predictor` (docs/predictor.md)."""
    from jaxnmpc.predictor import PredictorConfig

    return PredictorConfig(method=args.predictor)


_PREDICTOR_HELP = ("the predictor's online update: the sliding window's Levenberg-Marquardt fit "
                   "(window, more accurate on smooth motions) or recursive least squares "
                   "(rls: cheaper, and quicker to recover from an abrupt turn)")


def _nonneg_int(value):
    try:
        x = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int, got {value!r}") from None
    if x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return x


def _log(msg):
    print(msg, flush=True)


# --- the paper's experiments (jaxnmpc.paper) -----------------------------------------------------

def cmd_paper(args):
    from jaxnmpc import paper

    paper.run_paper(args.out, Np=args.Np, Nc=args.Nc, seed=args.seed,
                    duration_rectangle=args.duration_rectangle,
                    duration_target=args.duration_target, predictor_steps=args.predictor_steps,
                    animate=not args.no_animation, log=_log)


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
                              clearance_constraint=0.0 if args.no_clearance_constraint else 1.0)
    m = paper.run_experiment(args.scenario, scene, config, args.out, seed=args.seed,
                             noise=args.noise, animate=not args.no_animation, progress=_log,
                             plant=args.plant, predictor_config=_predictor(args))
    _log("\n" + paper.summary({args.scenario: m}))


def cmd_predictor(args):
    from jaxnmpc import paper

    paper.report_predictor(paper.run_predictor(args.out, steps=args.steps), log=_log)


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
        studies.weights_study(args.out, args.scenario, args.Q, args.R, args.duration, args.chunk,
                              log=_log)
    else:
        studies.horizons_study(args.out, args.scenario, args.pairs, args.duration, log=_log)


def _precision(args) -> None:
    """The commands that differentiate run in float64 unless asked otherwise: the float32 loop
    is piecewise at the scale of a finite-difference step (docs/sensitivity.md)."""
    import jax

    jax.config.update("jax_enable_x64", args.precision == "float64")


def cmd_sensitivity(args):
    from jaxnmpc import studies

    _precision(args)
    studies.sensitivity_study(args.out, args.scenario, args.duration, args.objective, args.check,
                              args.differentiation, log=_log)


def cmd_monte_carlo(args):
    from jaxnmpc import studies

    _distributed(args)
    studies.monte_carlo_study(args.out, args.scenes, args.duration, args.seed, args.chunk,
                              predictor_config=_predictor(args), log=_log)


def cmd_tune(args):
    from jaxnmpc import studies

    _distributed(args)
    _precision(args)
    studies.tune_study(args.out, args.train, args.held_out, args.duration, args.steps,
                       args.learning_rate, args.differentiation, log=_log)


def cmd_oracle(args):
    from jaxnmpc import oracle, studies

    try:
        rungs = oracle.select(args.rungs.split(","))
    except ValueError as e:
        print(f"jaxnmpc: error: --{e}", file=sys.stderr)
        return 2
    _distributed(args)
    studies.oracle_study(args.out, args.scenes, args.duration, args.seed, args.duration_rectangle,
                         args.duration_target, rungs, args.chunk, log=_log)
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
                  sections=args.sections, log=_log)


# --- entry point --------------------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line saying what is wrong, exit status 2, no traceback."""
        self.exit(2, f"{self.prog}: error: {message}\n")


_NO_CACHE_HELP = "do not use the persistent compilation cache (docs/cache.md)"


def _add_paper(sub) -> None:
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


def _add_simulate(sub) -> None:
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
    sim.add_argument("--predictor", choices=("window", "rls"), default="window",
                     help=_PREDICTOR_HELP)
    sim.add_argument("--plant", choices=("builtin", "mujoco"), default="builtin",
                     help="what integrates the arm: the built-in RK4 plant, or MuJoCo (needs the "
                          "mujoco extra)")
    sim.set_defaults(func=cmd_simulate)


def _add_predictor(sub) -> None:
    prd = sub.add_parser("predictor", help="predictor accuracy and training time (Figs. 8-9)")
    prd.add_argument("--steps", type=_positive(int), default=200)
    prd.add_argument("--out", type=_out_dir, default=Path("out"))
    prd.set_defaults(func=cmd_predictor)


def _add_sweep(sub) -> None:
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


def _derivative_flags(parser) -> None:
    parser.add_argument("--precision", choices=("float64", "float32"), default="float64",
                        help="floating point of the differentiated loop (default float64)")
    parser.add_argument("--differentiation", choices=("unrolled", "implicit"),
                        default="unrolled",
                        help="derivatives through each solve's iterations (default: the "
                             "derivative of what ran, also where a solve stopped short) or by "
                             "the implicit-function theorem at its KKT point (cheaper; right "
                             "where the solves end stationary; docs/sensitivity.md)")


def _add_sensitivity(sub) -> None:
    sen = sub.add_parser("sensitivity", help="closed-loop derivatives and elasticities")
    sen.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    sen.add_argument("--objective", default="tracking",
                     choices=("tracking", "soft_min_clearance", "effort", "safe_tracking"))
    sen.add_argument("--duration", type=_duration, default=20.0)
    sen.add_argument("--check", action="store_true",
                     help="each derivative beside central differences at relative steps 1e-3 "
                          "and 1e-4, flagged where they disagree (the loop is not smooth "
                          "there) or disagree with the gradient")
    _derivative_flags(sen)
    sen.add_argument("--out", type=_out_dir, default=Path("out"))
    sen.set_defaults(func=cmd_sensitivity)


def _add_monte_carlo(sub) -> None:
    mc = sub.add_parser("monte-carlo", help="closed loop on random scenes")
    mc.add_argument("--scenes", type=_positive(int), default=256)
    mc.add_argument("--duration", type=_duration, default=30.0)
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument("--chunk", type=_positive(int), default=None)
    mc.add_argument("--predictor", choices=("window", "rls"), default="window",
                    help=_PREDICTOR_HELP)
    _distributed_flags(mc)
    mc.add_argument("--out", type=_out_dir, default=Path("out"))
    mc.set_defaults(func=cmd_monte_carlo)


def _add_tune(sub) -> None:
    tun = sub.add_parser("tune", help="tune log Q, log R by Adam on random scenes")
    tun.add_argument("--train", type=_positive(int), default=8)
    tun.add_argument("--held-out", type=_positive(int), default=8)
    tun.add_argument("--duration", type=_duration, default=20.0)
    tun.add_argument("--steps", type=_positive(int), default=10)
    tun.add_argument("--learning-rate", type=_positive(float), default=0.15)
    _derivative_flags(tun)
    _distributed_flags(tun)
    tun.add_argument("--out", type=_out_dir, default=Path("out"))
    tun.set_defaults(func=cmd_tune)


def _add_oracle(sub) -> None:
    from jaxnmpc.oracle import NAMES

    orc = sub.add_parser("oracle", help="the oracle ladder: the controller beside true "
                                        "positions, longer horizons and converged solves")
    orc.add_argument("--scenes", type=_nonneg_int, default=64,
                     help="random scenes besides the two paper scenes (0: none)")
    orc.add_argument("--duration", type=_duration, default=30.0, help="of each random scene [s]")
    orc.add_argument("--duration-rectangle", type=_duration, default=90.0)
    orc.add_argument("--duration-target", type=_duration, default=60.0)
    orc.add_argument("--seed", type=int, default=0)
    orc.add_argument("--rungs", default=",".join(NAMES),
                     help=f"comma-separated, among {','.join(NAMES)} (default: all)")
    orc.add_argument("--chunk", type=_positive(int), default=None)
    _distributed_flags(orc)
    orc.add_argument("--out", type=_out_dir, default=Path("out"))
    orc.set_defaults(func=cmd_oracle)


def _add_bench(sub) -> None:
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


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxnmpc", description=__doc__.splitlines()[0])
    p.add_argument("--no-cache", action="store_true", help=_NO_CACHE_HELP)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (_add_paper, _add_simulate, _add_predictor, _add_sweep, _add_sensitivity,
                _add_monte_carlo, _add_tune, _add_oracle, _add_bench):  # one subcommand each
        add(sub)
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
    elif getattr(args, "differentiation", None) == "unrolled":
        # loading the unrolled closed-loop gradient's executable back from the persistent
        # cache crashes this jaxlib's CPU backend (a segfault; compiling and writing it does
        # not): such a run compiles anew (docs/cache.md)
        cache.disable_compilation_cache()
        _log("[cache] off for this run: the unrolled gradient is not loaded from the cache "
             "(docs/cache.md)")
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
