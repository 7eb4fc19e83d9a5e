"""The command line's argument types and shared flag groups: each type turns one string into a
checked value or raises `argparse.ArgumentTypeError` naming what is wrong."""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from jaxnmpc.nmpc import NMPCConfig
from jaxnmpc.params import SAMPLING_PERIOD
from jaxnmpc.sensitivity import MODES

__all__ = ["derivative_flags", "distributed_flags", "duration", "FALLBACK_HELP", "floats", "ints",
           "iterations_flag",
           "NO_CACHE_HELP", "nonneg_float", "nonneg_int", "out_dir", "pairs", "PAPER_DEFAULTS",
           "Parser", "positive", "precision_flag", "PREDICTOR_HELP", "probability", "sections"]

# The defaults of NMPCConfig.paper(), read without building arrays (jax must not start before a
# multi-process run has initialised it).
PAPER_DEFAULTS = {f.name: f.default for f in dataclasses.fields(NMPCConfig)}
PREDICTOR_HELP = ("the predictor's online update: the sliding window's Levenberg-Marquardt fit "
                  "(window, more accurate on smooth motions) or recursive least squares "
                  "(rls: cheaper, and quicker to recover from an abrupt turn)")
FALLBACK_HELP = ("forecast each sphere by constant velocity while the network's recent errors "
                 "are the larger (after an abrupt turn or stop; docs/predictor.md)")
NO_CACHE_HELP = "do not use the persistent compilation cache (docs/cache.md)"


class Parser(argparse.ArgumentParser):
    def error(self, message):
        """One line saying what is wrong, exit status 2, no traceback."""
        self.exit(2, f"{self.prog}: error: {message}\n")


def out_dir(value: str) -> Path:
    path = Path(value)
    try:
        path.mkdir(parents=True, exist_ok=True)
        # a probe of its own: processes of one run may check a shared --out at the same time
        tempfile.TemporaryFile(dir=path).close()
    except OSError as e:
        raise argparse.ArgumentTypeError(f"--out {value}: not writable ({e.strerror})") from e
    return path


def positive(kind):
    def parse(value):
        try:
            x = kind(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {value!r}") from None
        if not np.isfinite(x) or x <= 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
        return x

    return parse


def duration(value):
    """A run of at least one sampling period: a shorter one has no step to simulate. Shorter
    than a metric's window is accepted; that metric is then null (docs/metrics.md)."""
    x = positive(float)(value)
    if x < SAMPLING_PERIOD:
        raise argparse.ArgumentTypeError(
            f"must be at least one sampling period ({SAMPLING_PERIOD} s), got {value}")
    return x


def nonneg_float(value):
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not np.isfinite(x) or x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return x


def probability(value):
    """A probability strictly between 0 and 1 (a miscoverage level alpha)."""
    x = nonneg_float(value)
    if not 0 < x < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value}")
    return x


def nonneg_int(value):
    try:
        x = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int, got {value!r}") from None
    if x < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return x


def floats(value):
    try:
        xs = [float(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {value!r}") from None
    if not xs or not all(np.isfinite(x) and x >= 0 for x in xs):
        raise argparse.ArgumentTypeError(f"expected finite numbers >= 0, got {value!r}")
    return xs


def ints(value):
    try:
        xs = [int(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ints, got {value!r}") from None
    if not all(x >= 1 for x in xs):
        raise argparse.ArgumentTypeError(f"expected ints >= 1, got {value!r}")
    return xs


def sections(value):
    from jaxnmpc.bench import SECTIONS

    names = tuple(v.strip() for v in value.split(","))
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown sections {unknown}; expected {SECTIONS}")
    return names


def pairs(value):
    try:
        pairs = [tuple(int(x) for x in p.split(":")) for p in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected Np:Nc,Np:Nc,..., got {value!r}") from None
    for p in pairs:
        if len(p) != 2 or p[0] < 1 or not 1 <= p[1] <= p[0]:
            raise argparse.ArgumentTypeError(f"each pair needs 1 <= Nc <= Np, got {p}")
    return pairs


def distributed_flags(p):
    """--distributed and how to join; each flag falls back to its environment variable."""
    from jaxnmpc.distributed import ENV, Settings

    p.add_argument("--distributed", action="store_true",
                   help="join a multi-process run (jax.distributed) first; docs/scaling.md")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help=f"process 0's address (default ${ENV['coordinator']} or detected)")
    p.add_argument("--num-processes", type=positive(int), default=None,
                   help=f"default ${ENV['num_processes']} or detected")
    p.add_argument("--process-id", type=int, default=None,
                   help=f"0..N-1 (default ${ENV['process_id']} or detected)")
    for name in ("init", "heartbeat", "shutdown"):
        p.add_argument(f"--{name}-timeout", type=positive(int), default=None, metavar="S",
                       help=f"seconds (default ${ENV[name + '_timeout']} or "
                            f"{getattr(Settings, name + '_timeout')})")


def precision_flag(parser, default: str) -> None:
    """--precision: the floating point of every array of the run (docs/controller.md, "The loop
    and round-off": in float32 round-off can decide the way round an obstacle)."""
    parser.add_argument("--precision", choices=("float32", "float64"), default=default,
                        help=f"floating point of the run (default {default}; float64 makes the "
                             f"closed loop reproducible across plants and devices, "
                             f"docs/controller.md)")


def iterations_flag(parser) -> None:
    """--iterations: the SQP budget of each solve (`NMPCConfig.iterations`). A solve stops at
    its own stationary point whatever the budget; a larger one lets the slow solves get there
    (docs/nmpc.md, "What a larger budget buys")."""
    default = PAPER_DEFAULTS["iterations"]
    parser.add_argument("--iterations", type=positive(int), default=default,
                        help=f"SQP iterations of each solve at most (default {default}; a "
                             f"solve stops once certified, a capped one applies the best plan "
                             f"it saw; docs/nmpc.md)")


def derivative_flags(parser, differentiation: str, mode: str) -> None:
    """--precision, --iterations, --differentiation and --mode (defaults `differentiation`,
    `mode`)."""
    precision_flag(parser, "float64")
    parser.add_argument("--iterations", type=positive(int), default=None,
                        help="SQP iterations of each solve at most (default: 400 with implicit "
                             "derivatives, whose solves run to their KKT point; the preset's "
                             f"{PAPER_DEFAULTS['iterations']} with unrolled ones; "
                             "docs/sensitivity.md)")
    parser.add_argument("--differentiation", choices=("unrolled", "implicit"),
                        default=differentiation,
                        help="implicit: each solve run to its KKT point and differentiated "
                             "there by the implicit-function theorem (the run's derivative, "
                             "at a program size that does not grow with the budget); "
                             "unrolled: through the preset's real-time solves' iterations (the "
                             "derivative of what ran, also where a solve stopped short). "
                             f"Default {differentiation}; docs/sensitivity.md")
    parser.add_argument("--mode", choices=MODES, default=mode,
                        help="forward mode (a tangent per parameter, vmapped: one call, less "
                             "to compile and to hold in memory) or reverse mode (one backward "
                             "pass: a gradient that runs faster, for many parameters); auto: "
                             f"forward for a few numbers, else reverse. Default {mode}; "
                             "docs/sensitivity.md")
