"""Command line: see `python predict.py --help` and docs/training.md."""

import sys

from darswin_jax.train.cli import predict_main

if __name__ == "__main__":
    sys.exit(predict_main())
