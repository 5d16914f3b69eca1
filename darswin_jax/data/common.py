"""Constants and helpers shared by the data modules: RGB statistics, the depth validity rule, cache dir."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

# Depth beyond this (metres) is invalid, like the published data loader (docs/reference.md#data).
MAX_DEPTH = 8.0

# RGB statistics of the published data loader (dataset_synapse.py), channel order R, G, B, on [0, 1] images
# that include the black border outside the fisheye circle (docs/reference.md#data).
RGB_MEAN = np.array([0.2217, 0.1939, 0.1688], dtype=np.float32)
RGB_STD = np.array([0.1884, 0.1744, 0.1835], dtype=np.float32)


def normalize_rgb(rgb01: np.ndarray) -> np.ndarray:
    """(..., 3) RGB in [0, 1] → (rgb − RGB_MEAN) / RGB_STD, float32."""
    rgb01 = np.asarray(rgb01, dtype=np.float32)
    if rgb01.shape[-1] != 3:
        raise ValueError(f"normalize_rgb expects a trailing channel axis of 3, got shape {rgb01.shape}")
    return (rgb01 - RGB_MEAN) / RGB_STD


def denormalize_rgb(image: np.ndarray) -> np.ndarray:
    """Inverse of `normalize_rgb`: (..., 3) normalised image → RGB in [0, 1] (not clipped)."""
    return np.asarray(image, dtype=np.float32) * RGB_STD + RGB_MEAN


def valid_depth(depth: np.ndarray, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """The validity mask of a depth map: finite, > 0 and <= max_depth (the published loader's rule)."""
    depth = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0) & (depth <= max_depth)


def cache_dir(cache: str | os.PathLike | None = None) -> Path:
    """The data cache directory: `cache` if given, else $DARSWIN_CACHE, else ~/.cache/darswin_jax."""
    if cache is not None:
        path = Path(cache)
    elif os.environ.get("DARSWIN_CACHE"):
        path = Path(os.environ["DARSWIN_CACHE"])
    else:
        path = Path.home() / ".cache" / "darswin_jax"
    return path.expanduser()


# np.load parses a .npy header with ast.literal_eval, and CPython 3.11's AST constructor is not thread-safe: two
# loader threads parsing at once raised "SystemError: AST constructor recursion depth mismatch" (seen once in a
# 1500-step run on Python 3.11.7). The lock serialises only the header parse and memory map, not the reads.
_NPY_LOCK = threading.Lock()


def load_npy(path: str | os.PathLike, *, mmap_mode: str | None = None) -> np.ndarray:
    """`np.load` of one .npy file, safe to call from several loader threads at once."""
    with _NPY_LOCK:
        return np.load(path, mmap_mode=mmap_mode, allow_pickle=False)
