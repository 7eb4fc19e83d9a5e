"""Adam on log Q, log R over random scenes, held-out comparison: experiments/out/tune.*"""

from pathlib import Path

from jaxnmpc import studies
from jaxnmpc.cache import enable_compilation_cache

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    enable_compilation_cache()  # docs/cache.md
    studies.tune_study(out, n_train=6, n_eval=6, duration=20.0, steps=6)
