"""What the benchmark scripts share with `jaxnmpc bench`: the machine probe and `timed` (compile
apart, medians of repeats)."""

from jaxnmpc.bench.machine import machine  # noqa: F401  (re-exported for the scripts)
from jaxnmpc.bench.timing import timed  # noqa: F401
