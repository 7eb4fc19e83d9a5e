"""Timing helpers shared by the benchmark scripts: compile apart, medians of repeats."""

from __future__ import annotations

import statistics
import time

import jax

from jaxnmpc.benchmark import machine  # noqa: F401  (re-exported for the scripts)


def compile_and_time(fn, *args, repeats: int = 5, number: int = 10):
    """(compile seconds, median seconds per call) of a jitted fn."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            out = fn(*args)
        jax.block_until_ready(out)
        runs.append((time.perf_counter() - t0) / number)
    return compile_s, statistics.median(runs)
