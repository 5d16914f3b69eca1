"""Classification sources for encoder pre-training (`pretrain.py`): labelled panoramas that the fisheye `Loader`
renders like the depth data, each with a class label.

- `ImageFolderClasses(root)`: any image-folder dataset, one subfolder per class (ImageNet's layout). Each photo is
  taken as a pinhole view of `photo_fov_deg` (horizontal) looking forward and placed on an otherwise black
  equirectangular panorama, so the loader's fisheyes show it through the sampled lens (the DarSwin pre-training
  task: distorted photos).
- `ProceduralClasses(count)`: built in, no download: procedural scenes (`ProceduralSource`, seed 1, so none of them
  is a scene of the depth data) labelled by room size, `num_classes` bins of log floor area.

Both have the panorama-source interface the `Loader` reads (`names`, `key`, `split_indices`, `load`) and a
`labels` array (int32, one per panorama) and `class_names`; `load` gives a zero depth map (no depth is used).
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import cv2
import numpy as np

from darswin_jax.data.fisheye import panorama_rays
from darswin_jax.data.folders import read_rgb
from darswin_jax.data.split import indices_of_split, split_names

__all__ = ["ImageFolderClasses", "ProceduralClasses", "open_class_source", "photo_panorama", "room_size_class"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
# Room floor areas of the classic generator: each side uniform in [2.5, 12] m.
_AREA_RANGE = (2.5 * 2.5, 12.0 * 12.0)


@functools.lru_cache(maxsize=8)
def _photo_maps(height: int, photo_h: int, photo_w: int, fov_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (height, 2·height) from panorama pixels to photo pixels (−1 outside the photo's view)."""
    d = panorama_rays(height, 2 * height)
    x, y, z = d[..., 0], d[..., 1], -d[..., 2]  # z forward
    f = (photo_w / 2) / math.tan(math.radians(fov_deg) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        col = np.where(z > 1e-6, f * x / z + (photo_w - 1) / 2, -1.0)
        row = np.where(z > 1e-6, -f * y / z + (photo_h - 1) / 2, -1.0)
    outside = (col < -0.5) | (col > photo_w - 0.5) | (row < -0.5) | (row > photo_h - 0.5)
    col[outside], row[outside] = -10.0, -10.0  # read as the zero border
    return col.astype(np.float32), row.astype(np.float32)


def photo_panorama(photo: np.ndarray, *, fov_deg: float, height: int = 256) -> np.ndarray:
    """An equirectangular panorama (height, 2·height, 3) uint8 showing `photo` (H, W, 3) uint8 as a pinhole view of
    horizontal FOV `fov_deg` centred on the forward direction (−z); black elsewhere."""
    if photo.ndim != 3 or photo.shape[2] != 3:
        raise ValueError(f"photo must be (H, W, 3), got shape {photo.shape}")
    if not 0 < fov_deg < 180:
        raise ValueError(f"photo_fov_deg must lie in (0, 180), got {fov_deg}")
    col, row = _photo_maps(int(height), photo.shape[0], photo.shape[1], float(fov_deg))
    return cv2.remap(photo, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def room_size_class(lo, hi, num_classes: int, *, area: float | None = None, area_range=_AREA_RANGE) -> int:
    """The room-size class of a procedural scene: its floor area's bin among `num_classes` equal bins of log area
    over the generator's range (area: the floor area when the room is not the box [lo, hi])."""
    area = (hi[0] - lo[0]) * (hi[2] - lo[2]) if area is None else area
    a0, a1 = (math.log(v) for v in area_range)
    t = (math.log(area) - a0) / (a1 - a0)
    return int(min(max(math.floor(t * num_classes), 0), num_classes - 1))


class _Labelled:
    """The split, key and label bookkeeping shared by both sources."""

    names: list[str]
    labels: np.ndarray
    class_names: list[str]
    key: str

    def _split(self, split_seed: int, test_fraction: float) -> None:
        self.splits = split_names(self.names, seed=split_seed, test_fraction=test_fraction)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def __len__(self) -> int:
        return len(self.names)

    def split_indices(self, split: str) -> np.ndarray:
        return indices_of_split(self.names, self.splits, split)


class ImageFolderClasses(_Labelled):
    """root/<class>/<image>: every image of every class subfolder (sorted), labelled by its subfolder's rank."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        photo_fov_deg: float = 90.0,
        height: int = 256,
        split_seed: int = 0,
        test_fraction: float = 0.15,
        progress: bool = True,  # as every source takes it; listing a folder needs no bar
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"image folder {self.root} does not exist")
        classes = sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))
        if len(classes) < 2:
            raise ValueError(f"{self.root} must hold one subfolder per class (at least 2), found {len(classes)}")
        paths, labels = [], []
        for label, name in enumerate(classes):
            files = sorted(
                p for p in (self.root / name).rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not files:
                raise ValueError(f"class folder {self.root / name} holds no images ({', '.join(IMAGE_SUFFIXES)})")
            paths += files
            labels += [label] * len(files)
        if not 0 < photo_fov_deg < 180:
            raise ValueError(f"photo_fov_deg must lie in (0, 180), got {photo_fov_deg}")
        self.paths = paths
        self.names = [str(p.relative_to(self.root)) for p in paths]
        self.labels = np.asarray(labels, dtype=np.int32)
        self.class_names = classes
        self.photo_fov_deg, self.height = float(photo_fov_deg), int(height)
        self.key = f"folder-{self.root.resolve()}-n{len(paths)}-fov{photo_fov_deg:g}-split{split_seed}"
        self._split(split_seed, test_fraction)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        if not 0 <= index < len(self.paths):
            raise IndexError(f"image index {index} out of range [0, {len(self.paths)})")
        rgb = photo_panorama(read_rgb(self.paths[index]), fov_deg=self.photo_fov_deg, height=self.height)
        return rgb, np.zeros(rgb.shape[:2], np.float32)


class ProceduralClasses(_Labelled):
    """`count` procedural scenes of seed 1 (not the depth data's seed 0) of one `style`, panoramas height x
    2·height, labelled by room size (`room_size_class`: floor area bins over the style's range)."""

    def __init__(
        self,
        count: int = 600,
        *,
        num_classes: int = 8,
        height: int = 256,
        seed: int = 1,
        style: str = "classic",
        cache: str | os.PathLike | None = None,
        split_seed: int = 0,
        test_fraction: float = 0.15,
        progress: bool = True,
    ):
        from darswin_jax.data.procedural import ProceduralSource
        from darswin_jax.data.scenes import AREA_RANGE

        if not isinstance(num_classes, (int, np.integer)) or num_classes < 2:
            raise ValueError(f"num_classes must be an integer >= 2, got {num_classes!r}")
        self.scenes = ProceduralSource(count, height=height, seed=seed, style=style, cache=cache, progress=progress)
        self.names = self.scenes.names
        area_range = _AREA_RANGE if style == "classic" else AREA_RANGE
        labels = []
        for i in range(count):
            scene = self.scenes.scene(i)
            area = scene.floor_area() if style != "classic" else None
            labels.append(room_size_class(scene.lo, scene.hi, int(num_classes), area=area, area_range=area_range))
        self.labels = np.asarray(labels, dtype=np.int32)
        edges = np.exp(np.linspace(*(math.log(v) for v in area_range), int(num_classes) + 1))
        self.class_names = [f"floor {a:.0f}-{b:.0f} m2" for a, b in zip(edges[:-1], edges[1:], strict=True)]
        self.key = f"{self.scenes.key}-rooms{num_classes}"
        self._split(split_seed, test_fraction)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        rgb, _ = self.scenes.load(index)
        return rgb, np.zeros(rgb.shape[:2], np.float32)


def open_class_source(path: str | os.PathLike | None = None, **options) -> ImageFolderClasses | ProceduralClasses:
    """An image-folder dataset at `path`, or the built-in procedural classes when None (options go to either)."""
    if path is None:
        return ProceduralClasses(**options)
    return ImageFolderClasses(path, **options)
