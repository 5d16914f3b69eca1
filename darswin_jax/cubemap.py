"""The partial cubemap of a fisheye: the piecewise-perspective undistortion of the Swin(undis) baselines
(docs/model.md#baselines).

Five 90° perspective faces of a cube around the camera (front, right, left, up, down; the back face sees nothing of a
field of view below 180°) unrolled as a cross into one square canvas. Plane coordinates (a, b), a to the right and b
down: the front face is |a|, |b| <= 1, and each side face continues the front face outwards across their shared edge
(a in (1, A] is the right face, a in [−A, −1) the left, b in [−A, −1) the up and b in (1, A] the down face), so
that the canvas is continuous across every front-side edge. Each face is a perspective (gnomonic) image of its rays;
a side face shows only its half next to the front (θ < 90°). The canvas is cropped to the valid area: A = 2 − cot
θ_max, where the side faces meet the rim θ = θ_max on the axes. Its corners (|a| > 1 and |b| > 1) and a thin strip
beyond θ_max stay invalid (`canvas_mask`).

Camera frame and fisheye pixels are the data's (`darswin_jax.data.fisheye`): x right, y up, the camera looking along
−z. Pixel (row, col) of an S-pixel fisheye sits at u = −1 + 2·col/(S − 1), v = −1 + 2·row/(S − 1) (pixel centres
on linspace(−1, 1, S), the align-corners grid of `darswin_jax.gather`); r = √(u² + v²) with the rim r = 1 at θ_max,
φ = atan2(v, u), and its ray is (sin θ cos φ, −sin θ sin φ, −cos θ). Canvas pixel (row, col) of an N-pixel canvas
has its centre at a = −A + (col + ½)·2A/N, b = −A + (row + ½)·2A/N.

Every function handles one lens (ξ or a `lens.RadialLens`), traced or concrete; batch them with `jax.vmap`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import gather
from darswin_jax.lens import DEFAULT_FOV_DEG, RadialLens, as_lens

__all__ = [
    "FRONT",
    "SIDE_X",
    "SIDE_Y",
    "canvas_extent",
    "canvas_mask",
    "canvas_to_plane",
    "fisheye_to_ray",
    "from_cubemap",
    "plane_to_canvas",
    "plane_to_ray",
    "ray_to_fisheye",
    "ray_to_plane",
    "reproject_coords",
    "to_cubemap",
    "undistort_coords",
]

# Face classes of a plane point (`ray_to_plane`): the front face, the right/left faces, the up/down faces.
FRONT, SIDE_X, SIDE_Y = 0, 1, 2


def canvas_extent(fov_deg: float = DEFAULT_FOV_DEG) -> float:
    """A = 2 − cot θ_max: the canvas spans a, b in [−A, A] (the side faces cropped where they reach the rim)."""
    theta_max = math.radians(fov_deg) / 2
    if not 0 < theta_max < math.pi / 2:
        raise ValueError(f"the partial cubemap needs a field of view in (0, 180) degrees, got {fov_deg}")
    return 2.0 - 1.0 / math.tan(theta_max) if theta_max > math.pi / 4 else 1.0


def _plane_to_ray(a, b, xp):
    """Unit ray (..., 3) of plane point (a, b) (numpy or jnp, `xp`); a corner point takes the side face of its
    larger coordinate (its ray is not seen by the canvas; `canvas_mask` marks it invalid)."""
    abs_a, abs_b = xp.abs(a), xp.abs(b)
    front = (abs_a <= 1) & (abs_b <= 1)
    side_x = ~front & (abs_a >= abs_b)
    one = xp.ones_like(a)
    x = xp.where(front | ~side_x, a, xp.sign(a))
    y = xp.where(front | side_x, -b, -xp.sign(b))
    z = xp.where(front, -one, xp.where(side_x, abs_a - 2, abs_b - 2))
    ray = xp.stack([x, y, z], axis=-1)
    return ray / xp.sqrt(xp.sum(ray * ray, axis=-1, keepdims=True))


def plane_to_ray(a: jax.Array, b: jax.Array) -> jax.Array:
    """Unit camera-frame rays (..., 3) of plane points (a, b) (...)."""
    return _plane_to_ray(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp)


def ray_to_plane(ray: jax.Array, *, prefer_x: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Rays (..., 3) (any length, in front of the camera: z < 0) → plane point (a, b) and face class (FRONT, SIDE_X,
    SIDE_Y) of the face whose perspective image shows them.

    prefer_x (...) bool: whether a ray off the front face goes to a right/left face (default |x| >= |y|). A ray on a
    diagonal sees the cube edge between two side faces, which the net tears apart; callers on a pixel grid pass the
    exact comparison of their pixel coordinates, so that such rays land on the same side under any float rounding.
    """
    ray = jnp.asarray(ray, jnp.float32)
    x, y, z = ray[..., 0], ray[..., 1], ray[..., 2]
    depth = -z
    abs_x, abs_y = jnp.abs(x), jnp.abs(y)
    front = (depth >= abs_x) & (depth >= abs_y)
    side_x = ~front & ((abs_x >= abs_y) if prefer_x is None else prefer_x)
    # Each denominator is the largest coordinate of its own face, so it is > 0 where that branch is taken.
    safe = lambda d: jnp.where(d > 0, d, 1.0)  # noqa: E731
    fa, fb = x / safe(depth), -y / safe(depth)
    xa, xb = jnp.sign(x) * (2 - depth / safe(abs_x)), -y / safe(abs_x)
    ya, yb = x / safe(abs_y), -jnp.sign(y) * (2 - depth / safe(abs_y))
    a = jnp.where(front, fa, jnp.where(side_x, xa, ya))
    b = jnp.where(front, fb, jnp.where(side_x, xb, yb))
    face = jnp.where(front, FRONT, jnp.where(side_x, SIDE_X, SIDE_Y)).astype(jnp.int32)
    return a, b, face


def canvas_to_plane(row, col, *, size: int = 64, fov_deg: float = DEFAULT_FOV_DEG):
    """Canvas pixel coordinates (row, col) (pixel centres at integers) → plane point (a, b)."""
    extent = canvas_extent(fov_deg)
    scale = 2 * extent / size
    return -extent + (jnp.asarray(col) + 0.5) * scale, -extent + (jnp.asarray(row) + 0.5) * scale


def plane_to_canvas(a, b, *, size: int = 64, fov_deg: float = DEFAULT_FOV_DEG):
    """Plane point (a, b) → canvas pixel coordinates (row, col); the inverse of `canvas_to_plane`."""
    extent = canvas_extent(fov_deg)
    scale = size / (2 * extent)
    return (jnp.asarray(b) + extent) * scale - 0.5, (jnp.asarray(a) + extent) * scale - 0.5


def _rim_radius(curve: RadialLens, fov_deg: float) -> jax.Array:
    return curve.radius(jnp.float32(math.radians(fov_deg) / 2))


def fisheye_to_ray(row, col, lens, *, image_size: int = 64, fov_deg: float = DEFAULT_FOV_DEG) -> jax.Array:
    """Fisheye pixel coordinates (row, col) → unit camera-frame rays (..., 3) through the lens `xi` (ξ or a
    `lens.RadialLens`). Beyond the FOV circle (r > 1) a pixel gets the rim ray of its azimuth, as in the data."""
    curve = as_lens(lens)
    half = (image_size - 1) / 2
    u = jnp.asarray(col, jnp.float32) / half - 1
    v = jnp.asarray(row, jnp.float32) / half - 1
    r = jnp.hypot(u, v)
    theta = curve.angle(jnp.minimum(r, 1.0) * _rim_radius(curve, fov_deg))
    safe = jnp.where(r > 0, r, 1.0)
    cos_phi, sin_phi = jnp.where(r > 0, u / safe, 1.0), jnp.where(r > 0, v / safe, 0.0)
    st = jnp.sin(theta)
    return jnp.stack([st * cos_phi, -st * sin_phi, -jnp.cos(theta)], axis=-1)


def ray_to_fisheye(ray, lens, *, image_size: int = 64, fov_deg: float = DEFAULT_FOV_DEG):
    """Camera-frame rays (..., 3) → fisheye pixel coordinates (row, col) through the lens `xi`; rays beyond θ_max
    land on the rim (their angle is clamped, keeping every lens inside its domain)."""
    curve = as_lens(lens)
    ray = jnp.asarray(ray, jnp.float32)
    x, y, z = ray[..., 0], ray[..., 1], ray[..., 2]
    sin_part = jnp.hypot(x, y)
    theta = jnp.minimum(jnp.arctan2(sin_part, -z), jnp.float32(math.radians(fov_deg) / 2))
    r = curve.radius(theta) / _rim_radius(curve, fov_deg)
    safe = jnp.where(sin_part > 0, sin_part, 1.0)
    u = r * jnp.where(sin_part > 0, x / safe, 1.0)
    v = r * jnp.where(sin_part > 0, -y / safe, 0.0)
    half = (image_size - 1) / 2
    return (v + 1) * half, (u + 1) * half


@functools.lru_cache(maxsize=8)
def canvas_mask(size: int = 64, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """(size, size) bool, read-only: the canvas pixels a fisheye of `fov_deg` sees (inside the cross of faces and
    within θ_max). The same for every lens: the canvas is a function of the ray only."""
    extent = canvas_extent(fov_deg)
    t = -extent + (np.arange(size) + 0.5) * (2 * extent / size)
    b, a = np.meshgrid(t, t, indexing="ij")
    ray = _plane_to_ray(a, b, np)
    cross = (np.abs(a) <= 1) | (np.abs(b) <= 1)
    inside = -ray[..., 2] >= math.cos(math.radians(fov_deg) / 2) - 1e-9
    out = cross & inside
    out.setflags(write=False)
    return out


def undistort_coords(
    xi, *, image_size: int = 64, size: int = 64, fov_deg: float = DEFAULT_FOV_DEG
) -> tuple[jax.Array, jax.Array]:
    """The fisheye pixel coordinates (row, col) (size, size) of every canvas pixel centre under the lens `xi`."""
    t = jnp.arange(size, dtype=jnp.float32)
    a, b = canvas_to_plane(t[:, None], t[None, :], size=size, fov_deg=fov_deg)
    return ray_to_fisheye(plane_to_ray(a, b), xi, image_size=image_size, fov_deg=fov_deg)


def to_cubemap(image: jax.Array, lens, *, size: int = 64, fov_deg: float = DEFAULT_FOV_DEG) -> jax.Array:
    """The partial cubemap (size, size, C) of a fisheye image (S, S, C) through its lens `xi`: bilinear (align
    corners, zero outside the image), zero outside the valid canvas (`canvas_mask`)."""
    image = jnp.asarray(image)
    if image.ndim != 3 or image.shape[0] != image.shape[1]:
        raise ValueError(f"to_cubemap takes one square image (S, S, C), got shape {image.shape}; vmap over a batch")
    row, col = undistort_coords(lens, image_size=image.shape[0], size=size, fov_deg=fov_deg)
    out = gather.bilinear_rc(image, row, col)
    return out * jnp.asarray(canvas_mask(size, fov_deg), out.dtype)[..., None]


def _face_box(size: int, fov_deg: float) -> tuple[float, float]:
    """The first and last canvas pixel indices whose centres lie on the front face (|a| <= 1), on either axis
    (Python floats: `plane_to_canvas` of a = ∓1, rounded inwards)."""
    extent = canvas_extent(fov_deg)
    scale = size / (2 * extent)
    lo, hi = (extent - 1) * scale - 0.5, (extent + 1) * scale - 0.5
    return float(math.ceil(lo - 1e-6)), float(math.floor(hi + 1e-6))


def reproject_coords(
    xi, *, image_size: int = 64, size: int = 64, fov_deg: float = DEFAULT_FOV_DEG
) -> tuple[jax.Array, jax.Array]:
    """The canvas coordinates (row, col) (image_size, image_size) of every fisheye pixel's ray under the lens `xi`,
    clamped so that no bilinear tap leaves the cross of faces: a side-face point keeps its coordinate along the
    face's edge inside the front face's range of pixel centres (it still interpolates across its edge with the
    front face), a front-face point next to a corner of the front face moves onto its last pixel centres, and
    every point stays on the canvas' pixel centres (so the four weights are all valid and sum to 1)."""
    t = jnp.arange(image_size, dtype=jnp.float32)
    ray = fisheye_to_ray(t[:, None], t[None, :], xi, image_size=image_size, fov_deg=fov_deg)
    # |u| >= |v| exactly, on the integer grid (|x| >= |y| for the pixel's ray)
    k = np.abs(2 * np.arange(image_size) - (image_size - 1))
    a, b, face = ray_to_plane(ray, prefer_x=jnp.asarray(k[None, :] >= k[:, None]))
    row, col = plane_to_canvas(a, b, size=size, fov_deg=fov_deg)
    lo, hi = _face_box(size, fov_deg)
    out_r = (row < lo) | (row > hi)
    out_c = (col < lo) | (col > hi)
    corner = (face == FRONT) & out_r & out_c
    row = jnp.where((face == SIDE_X) | corner, jnp.clip(row, lo, hi), row)
    col = jnp.where((face == SIDE_Y) | corner, jnp.clip(col, lo, hi), col)
    return jnp.clip(row, 0.0, size - 1.0), jnp.clip(col, 0.0, size - 1.0)


def from_cubemap(canvas: jax.Array, lens, *, image_size: int = 64, fov_deg: float = DEFAULT_FOV_DEG) -> jax.Array:
    """A canvas (N, N, C) (e.g. a depth map predicted on the cubemap) back on the fisheye pixels (image_size,
    image_size, C) of the lens `xi`: each pixel reads its ray's canvas point bilinearly (`reproject_coords`)."""
    canvas = jnp.asarray(canvas)
    if canvas.ndim != 3 or canvas.shape[0] != canvas.shape[1]:
        raise ValueError(f"from_cubemap takes one square canvas (N, N, C), got shape {canvas.shape}; vmap over a batch")
    row, col = reproject_coords(lens, image_size=image_size, size=canvas.shape[0], fov_deg=fov_deg)
    return gather.bilinear_rc(canvas, row, col)
