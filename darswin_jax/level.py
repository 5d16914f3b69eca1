"""Levelling a tilted fisheye with the camera's gravity: the view a level camera at the same place and heading sees
through the same lens, resampled from the tilted image, and a depth map of that level view mapped back.

The tilt is the camera's pitch and roll (degrees) with world = R · camera, R = R_pitch · R_roll (the built-in
scenes' convention, `data.fisheye.fisheye_rays`): pitch > 0 looks up, roll turns the image about the optical axis.
Camera frame: x right, y up, optical axis −z. Images are square S² fisheyes whose FOV circle is inscribed: pixel j's
centre lies at (2j + 1) / S − 1 of the unit radius, as in the test sets and the model's input (an S² image
area-averaged from a larger render). A level pixel whose ray falls outside the tilted camera's FOV has no source: it
takes a fill value (black) and is marked invalid, and tilted pixels whose level ray leaves the level FOV get no depth
back (half a pixel of slack at the rim). Depth is the distance along each ray, the same in both views. Pure numpy on
the host (cv2 remaps).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from darswin_jax import lens

__all__ = ["crescent_mask", "level_depth_back", "level_image", "level_maps", "tilt_rotation"]


def tilt_rotation(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R (3, 3) with world = R · camera for a camera pitched by `pitch_deg` and rolled by `roll_deg`."""
    for name, value in (("pitch_deg", pitch_deg), ("roll_deg", roll_deg)):
        if not np.isfinite(value) or abs(value) > 90:
            raise ValueError(f"{name} must be a finite angle within ±90°, got {value!r}")
    p, q = math.radians(pitch_deg), math.radians(roll_deg)
    r_pitch = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    r_roll = np.array([[math.cos(q), -math.sin(q), 0], [math.sin(q), math.cos(q), 0], [0, 0, 1]])
    return r_pitch @ r_roll


def _grid(size: int) -> np.ndarray:
    """Pixel centres (size,) in units of the FOV circle's radius."""
    return (2.0 * np.arange(size) + 1.0) / size - 1.0


def _circle(size: int, slack: float = 0.0) -> np.ndarray:
    """(size, size) bool: the pixel centres within the FOV circle, widened by `slack` (in units of its radius)."""
    t = _grid(size)
    return np.hypot(t[:, None], t[None, :]) <= 1.0 + slack


def _rim_slope(curve: lens.RadialLens, fov_deg: float, focal: float) -> float:
    """dr/dθ at the FOV's rim (r = 1): the lens continued linearly over the rim's half-pixel slack."""
    theta_max, h = math.radians(fov_deg) / 2, 1e-4
    return float((1.0 - curve.radius_np(theta_max - h, focal)) / h)


@functools.lru_cache(maxsize=32)
def _rays(curve: lens.RadialLens, fov_deg: float, size: int) -> np.ndarray:
    """Camera-frame unit rays (size, size, 3) of the square fisheye's pixel centres (beyond the circle: the lens
    continued linearly from its rim)."""
    t = _grid(size)
    v, u = np.meshgrid(t, t, indexing="ij")
    r = np.hypot(u, v)
    focal = curve.focal_for_fov_np(fov_deg, width=2.0)
    theta = curve.angle_np(np.minimum(r, 1.0), focal) + np.maximum(r - 1.0, 0.0) / _rim_slope(curve, fov_deg, focal)
    phi = np.arctan2(v, u)
    rays = np.stack([np.sin(theta) * np.cos(phi), -np.sin(theta) * np.sin(phi), -np.cos(theta)], axis=-1)
    rays.setflags(write=False)
    return rays


def _project(curve: lens.RadialLens, rays: np.ndarray, fov_deg: float, size: int) -> tuple[np.ndarray, ...]:
    """Camera-frame rays (..., 3) → (rows, cols) float32 pixel coordinates and `inside` (within the FOV circle and
    its half-pixel slack)."""
    theta_max = math.radians(fov_deg) / 2
    theta = np.arccos(np.clip(-rays[..., 2], -1.0, 1.0))
    focal = curve.focal_for_fov_np(fov_deg, width=2.0)
    over = np.maximum(theta - theta_max, 0.0)
    r = curve.radius_np(np.minimum(theta, theta_max), focal) + over * _rim_slope(curve, fov_deg, focal)
    inside = r <= 1.0 + 1.0 / size
    phi = np.arctan2(-rays[..., 1], rays[..., 0])
    half = size / 2
    cols = (r * np.cos(phi) + 1.0) * half - 0.5
    rows = (r * np.sin(phi) + 1.0) * half - 0.5
    return rows.astype(np.float32), cols.astype(np.float32), inside


def _check(curve, fov_deg: float, size: int) -> lens.RadialLens:
    curve = lens.host_lens(curve)
    if lens.lens_shape(curve):
        raise ValueError("level: one lens for the image (a lens without a batch of parameters)")
    curve.check(float(fov_deg))
    if not isinstance(size, (int, np.integer)) or size < 2:
        raise ValueError(f"size must be an integer >= 2, got {size!r}")
    return curve


def level_maps(
    curve, pitch_deg: float, roll_deg: float, *, size: int = 64, fov_deg: float = lens.DEFAULT_FOV_DEG, back=False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, valid) (size, size): for each pixel of the level view, where to sample the tilted image (pixel
    coordinates), and whether that ray lies inside the tilted camera's FOV circle; with back=True the other way:
    for each pixel of the tilted image, where its ray falls in the level view. `curve`: ξ or a `lens.RadialLens`."""
    curve = _check(curve, fov_deg, size)
    rot = tilt_rotation(pitch_deg, roll_deg)
    rays = _rays(curve, float(fov_deg), int(size))
    own_circle = _circle(size, 1.0 / size)
    # level → tilted: camera = Rᵀ · world (rows of rays @ R); tilted → level: world = R · camera (rays @ Rᵀ)
    moved = rays @ rot.T if back else rays @ rot
    rows, cols, inside = _project(curve, moved, float(fov_deg), int(size))
    return rows, cols, inside & own_circle


def level_image(
    image: np.ndarray,
    curve,
    pitch_deg: float,
    roll_deg: float,
    *,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    fill: float | np.ndarray = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A tilted square fisheye (S, S) or (S, S, C) → (its level view, float32, bilinear; valid (S, S) bool): what a
    level camera at the same place sees through the same lens, `fill` (a value or one per channel; black for an RGB
    image in [0, 1]) inside the FOV circle where the tilted image has no source (the corners beyond the circle are
    resampled as they fall)."""
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] != image.shape[1]:
        raise ValueError(f"level_image: a square (S, S) or (S, S, C) image, got shape {image.shape}")
    rows, cols, valid = level_maps(curve, pitch_deg, roll_deg, size=image.shape[0], fov_deg=fov_deg)
    out = cv2.remap(image.astype(np.float32), cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[~valid & _circle(image.shape[0], 1.0 / image.shape[0])] = fill  # corners: as resampled
    return out, valid


def level_depth_back(
    depth: np.ndarray, curve, pitch_deg: float, roll_deg: float, *, fov_deg: float = lens.DEFAULT_FOV_DEG
) -> tuple[np.ndarray, np.ndarray]:
    """A depth map (S, S) of the level view → (the tilted image's depth, float32, bilinear; covered (S, S) bool):
    each tilted pixel reads the level view where its ray falls; 0 and not covered where that is outside the level
    FOV circle."""
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2 or depth.shape[0] != depth.shape[1]:
        raise ValueError(f"level_depth_back: a square (S, S) depth map, got shape {depth.shape}")
    rows, cols, covered = level_maps(curve, pitch_deg, roll_deg, size=depth.shape[0], fov_deg=fov_deg, back=True)
    out = cv2.remap(depth, cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out[~covered] = 0.0
    return out, covered


def crescent_mask(
    curve, pitch_deg: float, roll_deg: float, *, size: int = 64, fov_deg: float = lens.DEFAULT_FOV_DEG
) -> np.ndarray:
    """(size, size) bool: the pixels inside the FOV circle of a level view that a camera tilted by (pitch, roll) does
    not see (`level_maps`' invalid ones, within the circle)."""
    return ~level_maps(curve, pitch_deg, roll_deg, size=size, fov_deg=fov_deg)[2] & _circle(size)
