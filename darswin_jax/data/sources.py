"""Panorama sources: `open_source` (procedural scenes or a real folder); the split is in `data.split`."""

from __future__ import annotations

import os

__all__ = ["open_source"]


def open_source(path: str | os.PathLike | None = None, **options):
    """A panorama source: built-in procedural scenes when `path` is None, else a real panorama folder.

    Procedural options: count (`procedural.PANORAMAS`, 300), height (512; width 2·height), seed, cache, split_seed,
    progress.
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
