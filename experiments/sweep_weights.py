"""8 x 8 Q x R sweep of the full rectangle experiment: experiments/out/sweep_weights.*"""

from pathlib import Path

from jaxnmpc import studies

if __name__ == "__main__":
    out = Path(__file__).parent / "out"
    out.mkdir(exist_ok=True)
    studies.weights(out)
