"""The rectangle experiment over (N_p, N_c) pairs, one compile each: out/sweep_horizons.*"""

from pathlib import Path

from jaxnmpc import studies
from jaxnmpc.cache import enable_compilation_cache

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    enable_compilation_cache()  # docs/cache.md
    studies.horizons_study(out, duration=30.0)
