"""Figs. 4-16 of the paper: both experiments. Same as `jaxnmpc paper --out paper_out`."""

import sys

from jaxnmpc.cli import main

if __name__ == "__main__":
    sys.exit(main(["paper", *sys.argv[1:]]))
