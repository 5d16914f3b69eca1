"""Command line: see `python pretrain.py --help` and docs/training.md#pre-training."""

import sys

from darswin_jax.train.cli import pretrain_main

if __name__ == "__main__":
    sys.exit(pretrain_main())
