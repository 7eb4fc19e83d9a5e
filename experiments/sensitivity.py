"""Closed-loop elasticities of a 400-step rectangle run: experiments/out/sensitivity.*"""

from pathlib import Path

from jaxnmpc import studies
from jaxnmpc.cache import enable_compilation_cache

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    enable_compilation_cache()  # docs/cache.md
    studies.sensitivity_study(out, duration=200.0)  # 400 steps: the memory target
