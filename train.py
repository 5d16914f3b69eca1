"""Command line: see `python train.py --help` and docs/training.md."""

import sys

from darswin_jax.train.cli import train_main

if __name__ == "__main__":
    sys.exit(train_main())
