"""8 x 8 Q x R sweep of the full rectangle experiment: experiments/out/sweep_weights.*"""

from pathlib import Path

from jaxnmpc import studies
from jaxnmpc.cache import enable_compilation_cache

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    enable_compilation_cache()  # docs/cache.md
    studies.weights_study(out)
