"""Figs. 8-9: the online MLP against constant-velocity and constant-acceleration extrapolation on
motions (9) and (10), and its training time per sample. Same as `jaxnmpc predictor`."""

import sys

from jaxnmpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["predictor", *sys.argv[1:]]))
