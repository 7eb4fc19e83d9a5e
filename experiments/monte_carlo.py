"""256 random scenes: collision rate and tracking distribution: experiments/out/monte_carlo.*"""

from pathlib import Path

from jaxnmpc import studies
from jaxnmpc.cache import enable_compilation_cache

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    enable_compilation_cache()  # docs/cache.md
    studies.monte_carlo_study(out)
