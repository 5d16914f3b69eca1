"""Data for DarSwin-Unet: panorama sources, fisheye synthesis, ξ bands, test sets and the batch loader.

A batch is a dict of numpy arrays: image (B, 64, 64, 3) float32 normalised with the published RGB statistics,
depth (B, 64, 64) float32 metres (0 where invalid), mask (B, 64, 64) bool, xi (B,) float32. See docs/data.md.
"""

from darswin_jax.data.augment import augment_sample, roll_polar, rotate_sample
from darswin_jax.data.bands import (
    TEST_XIS,
    XI_BANDS,
    LensFamily,
    LensMixture,
    draw_xi,
    lens_distribution,
    resolve_xi_range,
)
from darswin_jax.data.classes import ImageFolderClasses, ProceduralClasses, open_class_source
from darswin_jax.data.common import (
    MAX_DEPTH,
    RGB_MEAN,
    RGB_STD,
    cache_dir,
    denormalize_rgb,
    normalize_rgb,
    valid_depth,
)
from darswin_jax.data.fisheye import fisheye_from_panorama, fisheye_rays, panorama_rays
from darswin_jax.data.fisheye_folders import FisheyeFolderSource, is_fisheye_folder, native_batches, render_view
from darswin_jax.data.floor import image_blind_floor
from darswin_jax.data.loader import Loader, render_sample
from darswin_jax.data.procedural import ProceduralSource, render_fisheye, render_panorama, scene_from_seed
from darswin_jax.data.sources import open_source
from darswin_jax.data.split import split_names
from darswin_jax.data.testsets import test_set, test_sets

__all__ = [
    "FisheyeFolderSource",
    "ImageFolderClasses",
    "ProceduralClasses",
    "open_class_source",
    "MAX_DEPTH",
    "RGB_MEAN",
    "RGB_STD",
    "TEST_XIS",
    "XI_BANDS",
    "LensFamily",
    "LensMixture",
    "Loader",
    "ProceduralSource",
    "augment_sample",
    "cache_dir",
    "denormalize_rgb",
    "draw_xi",
    "fisheye_from_panorama",
    "fisheye_rays",
    "image_blind_floor",
    "is_fisheye_folder",
    "native_batches",
    "normalize_rgb",
    "open_source",
    "panorama_rays",
    "render_fisheye",
    "render_panorama",
    "render_sample",
    "render_view",
    "lens_distribution",
    "resolve_xi_range",
    "roll_polar",
    "rotate_sample",
    "scene_from_seed",
    "split_names",
    "test_set",
    "test_sets",
    "valid_depth",
]
