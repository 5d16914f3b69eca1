"""Diagnostic and ablation experiments, each a `python -m darswin_jax.experiments.NAME` command."""

from __future__ import annotations

import csv
import pathlib

__all__ = ["write_csv"]


def write_csv(path: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    """Rows (dicts) as a CSV with a header: every key of any row, in first-seen order; missing cells empty."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    return path
