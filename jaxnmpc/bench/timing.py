"""The one timing helper of the benchmarks: compilation apart from the run, medians of repeats."""

from __future__ import annotations

import statistics
import time

import jax

__all__ = ["executable", "timed"]


def timed(fn, *args, repeats: int = 1, number: int = 1, clock=time.perf_counter):
    """(compile_s, run_s, out) of fn(*args).

    A jitted fn (one with `.lower`) is lowered and compiled first, and that time is compile_s;
    anything else (a compiled executable, a peer's solve) has compile_s = 0. The run is then
    timed `repeats` times, each over `number` calls blocked on their result: run_s is the median
    seconds per call by `clock` (wall time; `time.process_time` for the CPU time of all threads),
    out the last call's result.
    """
    compile_s = 0.0
    if hasattr(fn, "lower"):
        t0 = time.perf_counter()
        fn = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = clock()
        for _ in range(number):
            out = fn(*args)
        jax.block_until_ready(out)
        runs.append((clock() - t0) / number)
    return compile_s, statistics.median(runs), out


def executable(fn, *args):
    """(compile_s, executable) of a jitted fn lowered and compiled for these arguments, for the
    loops that call it once per problem (each call then timed by `timed`, compile_s 0)."""
    _, compile_s, exe = timed(lambda: fn.lower(*args).compile())
    return compile_s, exe
