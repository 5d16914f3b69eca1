"""Panorama sources: the seeded train/test split, and `open_source` (procedural scenes or a real folder)."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["split_names", "indices_of_split", "open_source", "SPLITS"]

SPLITS = ("train", "test", "all")


def split_names(names: list[str], *, seed: int = 0, test_fraction: float = 0.15) -> dict[str, list[str]]:
    """Seeded train/test split of `names` (order-independent): {"train": [...], "test": [...]}, each sorted.

    The names are sorted, permuted with numpy's default_rng(seed), and the first round(test_fraction · n) (at
    least one, at most n − 1) become the test set, like the published 85/15 split.
    """
    if not 0 < test_fraction < 1:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    unique = sorted(set(names))
    if len(unique) != len(names):
        raise ValueError("panorama names must be unique")
    if len(unique) < 2:
        raise ValueError(f"a train/test split needs at least 2 panoramas, got {len(unique)}")
    order = np.random.default_rng(seed).permutation(len(unique))
    n_test = min(max(int(round(test_fraction * len(unique))), 1), len(unique) - 1)
    test = sorted(unique[i] for i in order[:n_test])
    train = sorted(unique[i] for i in order[n_test:])
    return {"train": train, "test": test}


def indices_of_split(names: list[str], splits: dict[str, list[str]], split: str) -> np.ndarray:
    """Positions in `names` of the panoramas of `split` ("train", "test" or "all"), ascending int64."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if split == "all":
        return np.arange(len(names), dtype=np.int64)
    wanted = set(splits[split])
    return np.array([i for i, n in enumerate(names) if n in wanted], dtype=np.int64)


def open_source(path: str | os.PathLike | None = None, **options):
    """A panorama source: built-in procedural scenes when `path` is None, else a real panorama folder.

    Procedural options: count (300), height (512; width 2·height), seed, cache, split_seed, progress.
    Folder options: see `folders.FolderSource` (layout "auto" | "published" | "plain", split_seed, on_error
    "raise" | "skip", manifest).
    Every source has `names`, `key` (a string naming its content, for caches), `split_indices(split)`,
    `load(i)` → (rgb (H, W, 3) uint8, depth (H, W) float32 metres) and `len()`.
    """
    if path is None:
        from darswin_jax.data.procedural import ProceduralSource

        return ProceduralSource(**options)
    from darswin_jax.data.folders import FolderSource

    return FolderSource(path, **options)
