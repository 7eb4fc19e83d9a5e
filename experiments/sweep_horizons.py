"""The rectangle experiment over (N_p, N_c) pairs, one compile each: out/sweep_horizons.*"""

from pathlib import Path

from jaxnmpc import studies

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    studies.horizons(out, duration=30.0)
