"""Command-line interface: `jaxnmpc paper | simulate | predictor | sweep | sensitivity |
monte-carlo | tune | oracle | bench`.

The parser (here), its argument types (`arguments`) and the commands (`commands`), which call
`paper` (the paper's experiments), `studies` (the studies beyond it) and `bench`. JAX is
imported with the parser, but no backend starts (no array is made) until a command runs, after a
multi-process run has initialised it.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from jaxnmpc import cache
from jaxnmpc.cli import commands
from jaxnmpc.cli.arguments import (
    FALLBACK_HELP,
    NO_CACHE_HELP,
    PAPER_DEFAULTS,
    PREDICTOR_HELP,
    Parser,
    derivative_flags,
    distributed_flags,
    duration,
    floats,
    ints,
    iterations_flag,
    nonneg_float,
    nonneg_int,
    out_dir,
    pairs,
    positive,
    precision_flag,
    probability,
    sections,
)

__all__ = ["build_parser", "main"]

# studies.MARGIN_SETTINGS, the flags a margin that is off refuses (studies is not imported here:
# no backend may start before a multi-process run has joined; tests/test_cli.py checks the two)
MARGIN_SETTINGS = ("reach_steps", "obstacle_speed")


def _add_paper(sub) -> None:
    paper = sub.add_parser("paper", help="reproduce both experiments of the paper (Figs. 4-16)")
    paper.add_argument("--out", type=out_dir, default="paper_out")
    paper.add_argument("--Np", type=positive(int), default=5)
    paper.add_argument("--Nc", type=positive(int), default=2)
    paper.add_argument("--seed", type=int, default=0)
    paper.add_argument("--duration-rectangle", type=duration, default=90.0)
    paper.add_argument("--duration-target", type=duration, default=60.0)
    paper.add_argument("--predictor-steps", type=positive(int), default=200)
    paper.add_argument("--no-animation", action="store_true")
    iterations_flag(paper)
    precision_flag(paper, "float32")
    paper.set_defaults(func=commands.cmd_paper)


def _add_simulate(sub) -> None:
    sim = sub.add_parser("simulate", help="run one closed-loop scene")
    sim.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    sim.add_argument("--Np", type=positive(int), default=5)
    sim.add_argument("--Nc", type=positive(int), default=2)
    sim.add_argument("--Q", type=nonneg_float, default=PAPER_DEFAULTS["Q"])
    sim.add_argument("--R", type=nonneg_float, default=PAPER_DEFAULTS["R"])
    sim.add_argument("--d-safe", type=nonneg_float, default=PAPER_DEFAULTS["d_safe"])
    sim.add_argument("--no-clearance-constraint", action="store_true")
    sim.add_argument("--noise", type=nonneg_float, default=0.0, help="measurement noise std [m]")
    sim.add_argument("--duration", type=duration, default=60.0)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", type=out_dir, default="out")
    sim.add_argument("--no-animation", action="store_true")
    sim.add_argument("--no-figures", action="store_true",
                     help="write the metrics only: no figures and no animation")
    sim.add_argument("--predictor", choices=("window", "rls"), default="window",
                     help=PREDICTOR_HELP)
    sim.add_argument("--fallback", action="store_true", help=FALLBACK_HELP)
    sim.add_argument("--plant", choices=("builtin", "mujoco"), default="builtin",
                     help="what integrates the arm: the built-in RK4 plant, or MuJoCo (needs the "
                          "mujoco extra)")
    iterations_flag(sim)
    precision_flag(sim, "float32")
    sim.set_defaults(func=commands.cmd_simulate)


def _add_predictor(sub) -> None:
    prd = sub.add_parser("predictor", help="predictor accuracy and training time (Figs. 8-9)")
    prd.add_argument("--steps", type=positive(int), default=200)
    prd.add_argument("--out", type=out_dir, default="out")
    prd.set_defaults(func=commands.cmd_predictor)


def _add_sweep(sub) -> None:
    swp = sub.add_parser("sweep", help="closed-loop sweep over weights (Q x R) or horizons")
    swp.add_argument("kind", choices=("weights", "horizons"))
    swp.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    swp.add_argument("--Q", type=floats, default=None, help="comma-separated Q values")
    swp.add_argument("--R", type=floats, default=None, help="comma-separated R values")
    swp.add_argument("--pairs", type=pairs, default=None, help="Np:Nc,... (horizons)")
    swp.add_argument("--separate", action="store_true",
                     help="horizons: a program per pair (each pair's own time per step), not "
                          "one padded program for all")
    swp.add_argument("--duration", type=duration, default=None)
    swp.add_argument("--chunk", type=positive(int), default=None, help="points per call")
    distributed_flags(swp)
    swp.add_argument("--out", type=out_dir, default="out")
    iterations_flag(swp)
    precision_flag(swp, "float32")
    swp.set_defaults(func=commands.cmd_sweep)


def _add_sensitivity(sub) -> None:
    sen = sub.add_parser("sensitivity", help="closed-loop derivatives and elasticities")
    sen.add_argument("--scenario", choices=("rectangle", "moving_target"), default="rectangle")
    sen.add_argument("--objective", default="tracking",
                     choices=("tracking", "soft_min_clearance", "effort", "safe_tracking"))
    sen.add_argument("--duration", type=duration, default=20.0)
    sen.add_argument("--check", action="store_true",
                     help="each derivative beside central differences at relative steps 1e-3 "
                          "and 1e-4, flagged where they disagree (the loop is not smooth "
                          "there) or disagree with the gradient")
    derivative_flags(sen, "implicit", "forward")
    sen.add_argument("--out", type=out_dir, default="out")
    sen.set_defaults(func=commands.cmd_sensitivity)


def _add_monte_carlo(sub) -> None:
    mc = sub.add_parser("monte-carlo", help="closed loop on random or adversarial scenes")
    mc.add_argument("--scenes", type=positive(int), default=256)
    mc.add_argument("--motions", choices=("random", "adversarial"), default="random",
                    help="the spheres' motions: smooth random ones, or zigzags, abrupt turns, "
                         "stop-and-go and gaps, each scene also run by the oracle rung "
                         "(docs/scenarios.md)")
    mc.add_argument("--margin", choices=("off", "max", "conformal"), default="off",
                    help="the prediction margin: none, the recent maximum error, or the online "
                         "conformal bound (docs/conformal.md)")
    mc.add_argument("--alpha", type=probability, default=None,
                    help="the conformal bound's miscoverage (default: the predictor's, 0.05)")
    mc.add_argument("--reach-steps", type=nonneg_int, default=None,
                    help="with a margin: the horizon steps bounded by each sphere's reach from "
                         "its last measurement rather than its forecast (default 2; 0: the "
                         "forecast's bound alone)")
    mc.add_argument("--obstacle-speed", type=nonneg_float, default=None,
                    help="with a margin: the speed [m/s] a sphere is assumed capable of until two "
                         "measurements have measured its own (default 0.15)")
    mc.add_argument("--duration", type=duration, default=30.0)
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument("--chunk", type=positive(int), default=None)
    mc.add_argument("--predictor", choices=("window", "rls"), default="window",
                    help=PREDICTOR_HELP)
    mc.add_argument("--fallback", action="store_true", help=FALLBACK_HELP)
    distributed_flags(mc)
    mc.add_argument("--out", type=out_dir, default="out")
    iterations_flag(mc)
    precision_flag(mc, "float32")
    mc.set_defaults(func=commands.cmd_monte_carlo)


def _add_tune(sub) -> None:
    tun = sub.add_parser("tune", help="tune log Q, log R by Adam on random scenes")
    tun.add_argument("--train", type=positive(int), default=8)
    tun.add_argument("--held-out", type=positive(int), default=8)
    tun.add_argument("--duration", type=duration, default=20.0)
    tun.add_argument("--steps", type=positive(int), default=10)
    tun.add_argument("--learning-rate", type=positive(float), default=0.15)
    derivative_flags(tun, "unrolled", "auto")
    distributed_flags(tun)
    tun.add_argument("--out", type=out_dir, default="out")
    tun.set_defaults(func=commands.cmd_tune)


def _add_oracle(sub) -> None:
    from jaxnmpc.oracle import NAMES

    orc = sub.add_parser("oracle", help="the oracle ladder: the controller beside true "
                                        "positions, longer horizons and converged solves")
    orc.add_argument("--scenes", type=nonneg_int, default=64,
                     help="random scenes besides the two paper scenes (0: none)")
    orc.add_argument("--duration", type=duration, default=30.0, help="of each random scene [s]")
    orc.add_argument("--duration-rectangle", type=duration, default=90.0)
    orc.add_argument("--duration-target", type=duration, default=60.0)
    orc.add_argument("--seed", type=int, default=0)
    orc.add_argument("--rungs", default=",".join(NAMES),
                     help=f"comma-separated, among {','.join(NAMES)} (default: all)")
    orc.add_argument("--chunk", type=positive(int), default=None)
    distributed_flags(orc)
    orc.add_argument("--out", type=out_dir, default="out")
    iterations_flag(orc)
    precision_flag(orc, "float32")
    orc.set_defaults(func=commands.cmd_oracle)


def _add_bench(sub) -> None:
    ben = sub.add_parser("bench", help="jaxnmpc against acados, CasADi SQP (also compiled to "
                                       "C), IPOPT and SciPy SLSQP")
    ben.add_argument("--quick", action="store_true", help="a few problems, small batches")
    ben.add_argument("--problems", type=positive(int), default=None)
    ben.add_argument("--batches", type=ints, default=None, help="jaxnmpc batch sizes, 1,16,...")
    ben.add_argument("--sections", type=sections, default=None,
                     help="comma-separated: compare, acados, loop, throughput, predictor, "
                          "growth, scaleout (default: all but scaleout, or the quick set)")
    ben.add_argument("--install-acados", action="store_true",
                     help="make acados's own environment (pip install comma-deps-acados) if "
                          "there is none, for the acados section")
    ben.add_argument("--out", type=out_dir, default="benchmarks")
    ben.set_defaults(func=commands.cmd_bench)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="jaxnmpc", description=__doc__.splitlines()[0])
    p.add_argument("--no-cache", action="store_true", help=NO_CACHE_HELP)
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for add in (_add_paper, _add_simulate, _add_predictor, _add_sweep, _add_sensitivity,
                _add_monte_carlo, _add_tune, _add_oracle, _add_bench):  # one subcommand each
        add(sub)
    for command in sub.choices.values():
        # accepted after the command too; SUPPRESS keeps an absent one from resetting the above
        command.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS,
                             help=NO_CACHE_HELP)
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
    margin_flags = [f for f in MARGIN_SETTINGS if getattr(args, f, None) is not None]
    if margin_flags and args.margin == "off":
        flags = ", ".join("--" + f.replace("_", "-") for f in margin_flags)
        print(f"jaxnmpc: error: {flags}: a setting of the prediction margin, which is off; "
              f"give --margin max or conformal", file=sys.stderr)
        return 2
    if args.no_cache:
        cache.disable_compilation_cache()
    else:
        _enable_cache()  # an unrolled derivative's run may turn it off (`commands.run`)
    if getattr(args, "distributed", False):
        from jaxnmpc import distributed

        try:
            s = commands.distributed_settings(args)
        except distributed.DistributedError as e:
            print(f"jaxnmpc: error: {e}", file=sys.stderr)
            return 2
        if not distributed.is_worker():  # the runtime's failures abort: watch from outside
            return distributed.supervise(sys.argv[1:] if argv is None else argv, s)
        distributed.run_worker(lambda: commands.run(args))
        return 0
    return commands.run(args) or 0


if __name__ == "__main__":
    sys.exit(main())
