"""The seeded train/test split of a panorama source: a leaf module that every source uses."""

from __future__ import annotations

import numpy as np

__all__ = ["split_names", "indices_of_split", "SPLITS"]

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
