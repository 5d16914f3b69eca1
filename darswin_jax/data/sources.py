"""Panorama sources: `open_source` (procedural scenes or a real folder); the split is in `data.split`."""

from __future__ import annotations

import os

__all__ = ["open_source"]


def open_source(path: str | os.PathLike | None = None, **options):
    """A panorama source: built-in procedural scenes when `path` is None, else a real panorama folder.

    Procedural options: count (`procedural.PANORAMAS`, 300), height (512; width 2·height), seed, cache, split_seed,
    progress.
    Folder options: see `folders.FolderSource` (layout "auto" | "published" | "plain", split_seed, on_error
    "raise" | "skip", manifest). A native fisheye folder (images/, depth/, calib.* or calib/), or a list of them,
    opens as one `fisheye_folders.FisheyeFolderSource` (split_seed, on_error, manifest, fov_deg).
    Every source has `names`, `key` (a string naming its content, for caches), `split_indices(split)`,
    `load(i)` → (rgb (H, W, 3) uint8, depth (H, W) float32 metres) and `len()`.
    """
    if path is None:
        from darswin_jax.data.procedural import ProceduralSource

        return ProceduralSource(**options)
    from darswin_jax.data.fisheye_folders import FisheyeFolderSource, is_fisheye_folder
    from darswin_jax.data.folders import FolderSource

    paths = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    fisheye = [is_fisheye_folder(p) for p in paths]
    if any(fisheye):
        if not all(fisheye):
            other = next(p for p, f in zip(paths, fisheye, strict=True) if not f)
            raise FileNotFoundError(
                f"{other} is not a fisheye folder (images/, depth/, calib.* or calib/): several --data folders train "
                "together only as fisheye folders"
            )
        options.pop("layout", None)
        return FisheyeFolderSource(paths, **options)
    if len(paths) != 1:
        raise ValueError(f"several panorama folders ({len(paths)}) cannot be opened as one source: pass one")
    return FolderSource(paths[0], **options)
