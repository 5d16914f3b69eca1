"""Command line: see `python evaluate.py --help` and docs/training.md."""

import sys

from darswin_jax.train.cli import evaluate_main

if __name__ == "__main__":
    sys.exit(evaluate_main())
