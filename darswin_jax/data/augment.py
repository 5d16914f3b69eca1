"""Training augmentation on the size² fisheye (docs/reference.md#data), applied identically to image, depth and mask.

The published loader's scheme: with p = 1/2 a rot90 by k ∈ {0..3} followed by a flip along a random axis; else
with p = 1/2 (1/4 overall) a rotation by an integer angle in [−20°, 19°] (bilinear for RGB, nearest for depth,
zero fill); else nothing. The unified lens is radially symmetric about the image centre, so every one of these
maps the FOV circle onto itself and keeps ξ (and the polar grid, hence the k-NN table) valid. A rotation about
the optical axis is an exact cyclic shift of the azimuth: on the polar grid, a counter-clockwise turn by
360°·s/256 is `np.roll(polar, s, axis=1)` (`roll_polar`); on the pixel grid only multiples of 90° are exact,
other angles resample.

"flip-crescent" is "flip" and then, for half the samples, what levelling a tilted camera's image leaves out
(`darswin_jax.level`): the crescent of the level view that a camera tilted by a random pitch (±20°) and roll (±12°)
does not see, black in the image and out of the depth mask, so that a model reads levelled views
(`predict.py --tilt`, `evaluate.py --level`) as it was trained.

"flip-noise" is "flip" and then Gaussian noise of a standard deviation drawn uniformly in [0, NOISE_MAX] (of the
[0, 1] RGB range, independent per pixel and channel) added inside the FOV circle and clipped to [0, 1]: the renders
are noise-free and a camera's are not (the lens estimator's recipe, docs/results/lens_estimator).
"""

from __future__ import annotations

import cv2
import numpy as np

from darswin_jax.data.common import valid_depth

__all__ = ["AUGMENTATIONS", "augment_sample", "rotate_sample", "roll_polar"]

AUGMENTATIONS = ("none", "flip", "published", "flip-crescent", "flip-noise")
# flip-crescent's tilts: uniform in ±CRESCENT_PITCH_DEG, ±CRESCENT_ROLL_DEG (the randomised scenes' camera poses)
CRESCENT_PITCH_DEG, CRESCENT_ROLL_DEG = 20.0, 12.0
NOISE_MAX = 0.03  # flip-noise: up to about 8 grey levels of 255


def rotate_sample(rgb: np.ndarray, depth: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn about the image centre by angle_deg counter-clockwise: RGB bilinear, depth nearest, 0 outside."""
    s = rgb.shape[0]
    m = cv2.getRotationMatrix2D(((s - 1) / 2.0, (s - 1) / 2.0), float(angle_deg), 1.0)
    flags = dict(borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rgb_r = cv2.warpAffine(rgb, m, (s, s), flags=cv2.INTER_LINEAR, **flags)
    depth_r = cv2.warpAffine(depth, m, (s, s), flags=cv2.INTER_NEAREST, **flags)
    return rgb_r, depth_r


def augment_sample(
    rng: np.random.Generator,
    rgb: np.ndarray,
    depth: np.ndarray,
    *,
    mode: str = "published",
    inside: np.ndarray | None = None,
    curve=None,
    fov_deg: float = 175.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Randomly augment one fisheye: rgb (S, S, 3), depth (S, S) (0 where invalid) → (rgb, depth, mask).

    mode "none" | "flip" (a random left-right flip only) | "published" (the scheme of the module docstring) |
    "flip-crescent" (needs the image's lens `curve` and `fov_deg`; the module docstring) | "flip-noise" (the
    module docstring).
    The mask is recomputed from the augmented depth, like the published loader. `inside` (S, S) bool, the FOV
    circle (see `fisheye.fov_mask`), zeroes what a small rotation resamples into the pixels outside it (a rim
    of about one pixel).
    """
    if mode not in AUGMENTATIONS:
        raise ValueError(f"augmentation must be one of {AUGMENTATIONS}, got {mode!r}")
    if mode in ("flip", "flip-crescent", "flip-noise"):
        if rng.random() < 0.5:
            rgb, depth = rgb[:, ::-1], depth[:, ::-1]
        if mode == "flip-noise":
            sigma = rng.uniform(0.0, NOISE_MAX)
            noise = rng.normal(0.0, sigma, rgb.shape).astype(np.float32)  # outside `inside`, cleared below
            rgb = np.clip(rgb + noise, 0.0, 1.0).astype(rgb.dtype)
        if mode == "flip-crescent":
            if curve is None:
                raise ValueError("flip-crescent augmentation needs the image's lens (curve=...)")
            if rng.random() < 0.5:
                pitch = rng.uniform(-CRESCENT_PITCH_DEG, CRESCENT_PITCH_DEG)
                roll = rng.uniform(-CRESCENT_ROLL_DEG, CRESCENT_ROLL_DEG)
                from darswin_jax.level import crescent_mask

                seen = ~crescent_mask(curve, pitch, roll, size=rgb.shape[0], fov_deg=fov_deg)
                rgb, depth = rgb * seen[..., None], depth * seen
    elif mode == "published":
        p = rng.random()
        if p < 0.5:
            k = int(rng.integers(0, 4))
            axis = int(rng.integers(0, 2))
            rgb = np.flip(np.rot90(rgb, k, axes=(0, 1)), axis=axis)
            depth = np.flip(np.rot90(depth, k, axes=(0, 1)), axis=axis)
        elif p < 0.75:
            rgb, depth = rotate_sample(
                np.ascontiguousarray(rgb), np.ascontiguousarray(depth), float(rng.integers(-20, 20))
            )
    rgb = np.ascontiguousarray(rgb)
    depth = np.ascontiguousarray(depth)
    if inside is not None:
        rgb = np.where(inside[..., None], rgb, 0).astype(rgb.dtype)
        depth = np.where(inside, depth, 0).astype(depth.dtype)
    mask = valid_depth(depth)
    return rgb, np.where(mask, depth, 0.0).astype(np.float32), mask


def roll_polar(polar: np.ndarray, shift: int) -> np.ndarray:
    """Rotate a polar image (rings, azimuths, ...) about the optical axis by `shift` azimuth steps (exact).

    With the sample grid of docs/reference.md#sample-grid (φ = 0 down, φ = 90° right), roll_polar(polar(img), s) is
    the polar image of img turned counter-clockwise (as displayed) by 360°·s/N_φ: s = 64 of 256 is np.rot90(img).
    """
    return np.roll(polar, shift, axis=1)
