"""Fisheye synthesis: an equirectangular RGB-D panorama seen through a radial lens (docs/reference.md#data): the
unified lens' ξ (a number) or any `lens.RadialLens`.

Panorama convention (the published code's, via skylibs): latitude-longitude, row 0 = straight up, the centre
column looks forward along −z, y is up and x right. A direction d maps to u = (1 + atan2(x, −z)/π)/2 and v =
arccos(y)/π in [0, 1], read at pixel coordinate (row, col) = (v·H − 0.5, u·W − 0.5) (pixel centres at
integers).

Fisheye convention (also the published code's): output pixel (row, col) has u = col, v = row on linspace(−1,
1, S), so the corner pixels' centres sit at ±1; r = √(u² + v²), φ = atan2(v, u); the FOV circle is r <= 1,
where θ = θ_max. The ray of a pixel is (sin θ cos φ, −sin θ sin φ, −cos θ): the camera looks along −z with the
image upright.

Camera rotation: d_world = R_yaw · R_pitch · R_roll · d, yaw about +y (a yaw adds yaw/360 to u), pitch about
+x (positive looks up), roll about the optical axis. The published code rotates the panorama itself; the yaw
convention here reproduces it (see `tests/test_data_fisheye.py` against tests/golden/warp.npz).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from darswin_jax import lens
from darswin_jax.data.common import MAX_DEPTH, valid_depth

__all__ = [
    "fisheye_from_panorama",
    "fisheye_rays",
    "fov_mask",
    "panorama_rays",
    "panorama_lookup",
]


def _check_common(curve: lens.RadialLens, fov_deg: float, size: int, name: str = "size") -> None:
    if not isinstance(size, (int, np.integer)) or isinstance(size, bool) or size < 2:
        raise ValueError(f"{name} must be an integer >= 2, got {size!r}")
    curve.check(float(fov_deg))
    if not 0 < fov_deg < 360:
        raise ValueError(f"fov_deg must lie in (0, 360), got {fov_deg}")


def _rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R = R_yaw · R_pitch · R_roll (3, 3), applied to column vectors (x right, y up, z backward)."""
    a, p, q = (math.radians(v) for v in (yaw_deg, pitch_deg, roll_deg))
    # yaw: rotates the forward vector (0, 0, −1) towards +x, so that longitude atan2(x, −z) grows by `a`
    r_yaw = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
    # pitch: forward (0, 0, −1) goes to (0, sin p, −cos p), i.e. up for p > 0
    r_pitch = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    r_roll = np.array([[math.cos(q), -math.sin(q), 0], [math.sin(q), math.cos(q), 0], [0, 0, 1]])
    return r_yaw @ r_pitch @ r_roll


@functools.lru_cache(maxsize=16)
def _camera_rays(
    curve: float | lens.RadialLens, fov_deg: float, size: int, inverse: str
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame unit rays (size, size, 3) float64 and the inside-FOV mask (r <= 1), read-only (cached; `curve`
    is a number ξ or a host lens, hashable)."""
    curve = lens.host_lens(curve)
    t = np.linspace(-1.0, 1.0, size)
    v, u = np.meshgrid(t, t, indexing="ij")  # v = row, u = column
    r = np.hypot(u, v)
    theta_max = math.radians(fov_deg) / 2
    focal = curve.focal_for_fov_np(fov_deg, width=2.0)  # rim r = 1 at θ_max (FOV circle inscribed)
    rc = np.minimum(r, 1.0)  # outside pixels are zeroed later; clamping keeps them finite for every lens
    if inverse == "closed":  # the lens' own inverse (closed form, or exact to float rounding)
        theta = curve.angle_np(rc, focal)
    elif inverse == "table":
        # The published generator: linear interpolation of r(θ) tabulated at 100 angles on [0, θ_max].
        th_tab = np.linspace(0.0, theta_max, 100)
        r_tab = curve.radius_np(th_tab, focal)
        theta = np.interp(rc, r_tab, th_tab)
    else:
        raise ValueError(f"inverse must be 'closed' or 'table', got {inverse!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_phi = np.where(r > 0, u / np.where(r > 0, r, 1), 1.0)
        sin_phi = np.where(r > 0, v / np.where(r > 0, r, 1), 0.0)
    st = np.sin(theta)
    rays = np.stack([st * cos_phi, -st * sin_phi, -np.cos(theta)], axis=-1)
    inside = r <= 1.0
    rays.setflags(write=False)
    inside.setflags(write=False)
    return rays, inside


def fisheye_rays(
    xi: float | lens.RadialLens,
    *,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    size: int = 64,
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame unit rays (size, size, 3) float64 of a size² fisheye, and its inside mask (size, size).

    `xi`: the unified lens' ξ or a `lens.RadialLens`. Uses the lens' exact inverse; pixels outside the FOV circle
    get the rim ray.
    """
    curve = lens.host_lens(xi)
    _check_common(curve, fov_deg, size)
    rays, inside = _camera_rays(curve, float(fov_deg), int(size), "closed")
    rot = _rotation(yaw_deg, pitch_deg, roll_deg)
    return rays @ rot.T, inside.copy()


def fov_mask(size: int = 64, render_size: int = 512) -> np.ndarray:
    """(size, size) bool: the output pixels whose depth comes from inside the FOV circle (lens-independent).

    Depth is read at the render pixel under each output pixel's centre (see `fisheye_from_panorama`), so this
    is that render pixel's r <= 1 on the render's linspace(−1, 1, render_size) grid.
    """
    idx = np.minimum(np.floor((np.arange(size) + 0.5) * render_size / size).astype(np.int64), render_size - 1)
    t = np.linspace(-1.0, 1.0, render_size)[idx] if render_size != size else np.linspace(-1.0, 1.0, size)
    return np.hypot(t[:, None], t[None, :]) <= 1.0


def panorama_rays(height: int, width: int) -> np.ndarray:
    """Unit rays (height, width, 3) float64 of an equirectangular panorama's pixel centres."""
    if height < 1 or width < 1:
        raise ValueError(f"panorama size must be positive, got {height}x{width}")
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    polar = np.pi * v[:, None]  # angle from +y (up)
    lon = np.pi * (2.0 * u[None, :] - 1.0)  # atan2(x, −z)
    s = np.sin(polar)
    return np.stack(np.broadcast_arrays(s * np.sin(lon), np.cos(polar), -s * np.cos(lon)), axis=-1)


def _directions_to_uv(rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) unit rays → panorama (u, v) in [0, 1] (u not wrapped: in [0, 1] by construction of atan2)."""
    u = 0.5 * (1.0 + np.arctan2(rays[..., 0], -rays[..., 2]) / np.pi)
    v = np.arccos(np.clip(rays[..., 1], -1.0, 1.0)) / np.pi
    return u, v


def panorama_lookup(pano: np.ndarray, u: np.ndarray, v: np.ndarray, *, order: int, wrap: bool = True) -> np.ndarray:
    """Sample a panorama (H, W) or (H, W, C) at (u, v) in [0, 1]: order 1 bilinear or 0 nearest.

    Longitude wraps around the seam (wrap=True), or u is wrapped into [0, 1) and the column then clamped at
    the borders (wrap=False, the published code's edge replication). Latitude always clamps (edge
    replication).
    """
    h, w = pano.shape[:2]
    flat = pano.reshape(h * w, -1)
    u = np.mod(u, 1.0)
    row = v * h - 0.5
    col = u * w - 0.5
    if order == 0:
        r0 = np.clip(np.floor(row + 0.5), 0, h - 1).astype(np.int64)
        c0 = np.floor(col + 0.5).astype(np.int64)
        c0 = np.mod(c0, w) if wrap else np.clip(c0, 0, w - 1)
        out = flat[r0 * w + c0]
    elif order == 1:
        if not wrap:
            col = np.clip(col, 0, w - 1)
        row = np.clip(row, 0, h - 1)
        rf = np.floor(row)
        cf = np.floor(col)
        wr = (row - rf)[..., None]
        wc = (col - cf)[..., None]
        r0 = rf.astype(np.int64)
        r1 = np.minimum(r0 + 1, h - 1)
        c0 = cf.astype(np.int64)
        c1 = c0 + 1
        if wrap:
            c0, c1 = np.mod(c0, w), np.mod(c1, w)
        else:
            c1 = np.minimum(c1, w - 1)
        top = flat[r0 * w + c0] * (1 - wc) + flat[r0 * w + c1] * wc
        bottom = flat[r1 * w + c0] * (1 - wc) + flat[r1 * w + c1] * wc
        out = top * (1 - wr) + bottom * wr
    else:
        raise ValueError(f"order must be 0 (nearest) or 1 (bilinear), got {order!r}")
    return out.reshape(u.shape + pano.shape[2:])


def _check_panorama(rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"panorama rgb must have shape (H, W, 3), got {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"panorama depth must have shape {rgb.shape[:2]} (the rgb's H, W), got {depth.shape}")
    h, w = depth.shape
    if h < 2 or w != 2 * h:
        raise ValueError(f"an equirectangular panorama is 2:1 (W = 2H, H >= 2), got {h}x{w}")
    if rgb.dtype == np.uint8:
        pass  # kept as uint8: the remap is faster on it and its 8-bit rounding is the source's own
    elif np.issubdtype(rgb.dtype, np.floating):
        if not np.all(np.isfinite(rgb)):
            raise ValueError("panorama rgb contains NaN or inf")
        if rgb.min() < -1e-6 or rgb.max() > 1 + 1e-6:
            raise ValueError(f"float panorama rgb must lie in [0, 1], got [{rgb.min():.4g}, {rgb.max():.4g}]")
    else:
        raise ValueError(f"panorama rgb must be uint8 or float in [0, 1], got dtype {rgb.dtype}")
    if not np.issubdtype(depth.dtype, np.floating):
        depth = depth.astype(np.float32)
    if np.isnan(depth).any():
        raise ValueError("panorama depth contains NaN")
    return rgb, depth


def fisheye_from_panorama(
    rgb: np.ndarray,
    depth: np.ndarray,
    xi: float | lens.RadialLens,
    *,
    yaw_deg: float = 0.0,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    size: int = 64,
    render_size: int = 512,
    max_depth: float = MAX_DEPTH,
    reference: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a fisheye of an equirectangular RGB-D panorama through a lens (docs/reference.md#data): `xi` is the
    unified lens' ξ or any `lens.RadialLens`; the FOV circle r <= 1 is θ <= fov_deg / 2.

    rgb (H, W, 3) uint8 or float in [0, 1], depth (H, W) metres (inf = far), W = 2H. Each pixel of a
    render_size² fisheye takes its ray's panorama value, bilinear for RGB and nearest for depth, seam-aware in
    longitude; outside the FOV circle is 0. The render is then resized to size² (RGB with area averaging,
    depth nearest at the pixel centres: only those depth pixels are computed). Returns rgb (size, size, 3)
    float32 in [0, 1], depth (size, size) float32 metres with 0 where invalid, and mask (size, size) bool =
    inside & finite & 0 < depth <= max_depth.

    reference=True follows the published generator step by step instead (pitch and roll must be 0): rotate the
    panorama by the yaw bilinearly (depth too), invert the lens from a 100-point table, clamp at the seam,
    resize RGB with cv2 INTER_LINEAR and depth with cv2 INTER_NEAREST (whose label grid is offset by 0.44 px
    at 64).
    """
    rgb, depth = _check_panorama(rgb, depth)
    curve = lens.host_lens(xi)
    _check_common(curve, fov_deg, size)
    _check_common(curve, fov_deg, render_size, "render_size")
    if render_size < size:
        raise ValueError(f"render_size ({render_size}) must be >= size ({size})")
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0, got {max_depth}")
    if reference:
        if pitch_deg or roll_deg:
            raise ValueError("reference=True supports a yaw only (the published generator's pitch and roll are 0)")
        fish_rgb, fish_depth = _render_reference(rgb, depth, curve, yaw_deg, fov_deg, render_size)
        if render_size != size:
            fish_rgb = cv2.resize(fish_rgb, (size, size), interpolation=cv2.INTER_LINEAR)
            fish_depth = cv2.resize(fish_depth, (size, size), interpolation=cv2.INTER_NEAREST)
        fish_rgb = fish_rgb.astype(np.float32)
        fish_depth = fish_depth.astype(np.float32)
    else:
        u, v, inside = _fast_uv(curve, float(fov_deg), int(render_size), pitch_deg, roll_deg)
        h, w = depth.shape
        # cv2.remap: bilinear with 1/32-px fixed-point weights; BORDER_WRAP joins the seam (columns taken mod
        # W), and rows are clamped so that the wrap never reaches across the poles (edge replication in
        # latitude). u in [0, 1] plus the yaw offset in [0, W): one conditional subtraction brings columns
        # into [−0.5, W − 0.5) (np.mod is ~30x slower here)
        map_col = u * np.float32(w)
        map_col += np.float32((yaw_deg % 360.0) / 360.0 * w - 0.5)
        np.subtract(map_col, np.float32(w), out=map_col, where=map_col >= w - 0.5)
        map_row = v * np.float32(h)
        map_row -= np.float32(0.5)
        np.clip(map_row, 0, h - 1, out=map_row)
        src = rgb if rgb.dtype == np.uint8 else rgb.astype(np.float32, copy=False)
        fish_rgb = cv2.remap(src, map_col, map_row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        np.multiply(fish_rgb, _inside3(int(render_size), fish_rgb.dtype.str), out=fish_rgb)  # black outside
        fish_rgb = fish_rgb.astype(np.float32)
        scale = np.float32(1 / 255.0) if src.dtype == np.uint8 else np.float32(1.0)
        if render_size != size:
            fish_rgb = cv2.resize(fish_rgb, (size, size), interpolation=cv2.INTER_AREA)
            # cv2 INTER_NEAREST_EXACT's choice: source pixel floor((j + 0.5) · render_size / size), the one
            # under the output pixel's centre; only those rays are looked up.
            idx = np.minimum(np.floor((np.arange(size) + 0.5) * render_size / size).astype(np.int64), render_size - 1)
            sel = np.ix_(idx, idx)
            u, v, inside = u[sel], v[sel], inside[sel]
        fish_rgb *= scale
        u = u + np.float32(yaw_deg / 360.0)
        fish_depth = panorama_lookup(depth, u, v, order=0).astype(np.float32)
        fish_depth[~inside] = 0.0
    mask = valid_depth(fish_depth, max_depth)
    fish_depth = np.where(mask, fish_depth, 0.0).astype(np.float32)
    return np.clip(fish_rgb, 0.0, 1.0), fish_depth, mask


@functools.lru_cache(maxsize=4)
def _fast_base(size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lens-free float32 parts of the fisheye grid: clamped radius, cos φ, sin φ, inside mask (cached)."""
    t = np.linspace(-1.0, 1.0, size)
    v, u = np.meshgrid(t, t, indexing="ij")
    r = np.hypot(u, v)
    safe = np.where(r > 0, r, 1.0)
    out = (
        np.minimum(r, 1.0).astype(np.float32),
        np.where(r > 0, u / safe, 1.0).astype(np.float32),
        np.where(r > 0, v / safe, 0.0).astype(np.float32),
        r <= 1.0,
    )
    for a in out:
        a.setflags(write=False)
    return out


@functools.lru_cache(maxsize=8)
def _inside3(size: int, dtype: str) -> np.ndarray:
    """The FOV-circle mask as (size, size, 3) 0/1 of `dtype` (an in-place multiply needs no broadcast)."""
    out = np.repeat(_fast_base(size)[3][..., None], 3, axis=2).astype(np.dtype(dtype))
    out.setflags(write=False)
    return out


def _fast_uv(
    curve: float | lens.RadialLens, fov_deg: float, size: int, pitch_deg: float, roll_deg: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Panorama (u, v) of every fisheye pixel, float32, yaw 0 (the hot path of the loader: ~2 ms at 512²)."""
    curve = lens.host_lens(curve)
    r, cos_phi, sin_phi, inside = _fast_base(size)
    mirror = not (pitch_deg or roll_deg)
    if mirror:
        # Without pitch and roll the grid is mirror-symmetric: a left-right flip maps u to 1 − u, an up-down
        # flip maps v to 1 − v. Compute one quadrant (a quarter of the trigonometry) and mirror it.
        q = (size + 1) // 2
        r, cos_phi, sin_phi = r[:q, :q], cos_phi[:q, :q], sin_phi[:q, :q]
    focal = np.float32(curve.focal_for_fov_np(fov_deg, width=2.0))
    theta = curve.angle_np(r, focal)  # float32, the lens' parameters cast to it
    st = np.sin(theta)
    x, y, z = st * cos_phi, -st * sin_phi, -np.cos(theta)
    if not mirror:
        rot = _rotation(0.0, pitch_deg, roll_deg).astype(np.float32)
        x, y, z = (rot[i, 0] * x + rot[i, 1] * y + rot[i, 2] * z for i in range(3))
    u = np.float32(0.5) * (np.float32(1.0) + np.arctan2(x, -z) / np.float32(np.pi))
    v = np.arccos(np.clip(y, -1.0, 1.0)) / np.float32(np.pi)
    if mirror:
        rest = size - q  # columns (rows) mirrored from the first `rest` ones
        one = np.float32(1.0)
        u = np.concatenate([u, one - u[:, :rest][:, ::-1]], axis=1)
        v = np.concatenate([v, v[:, :rest][:, ::-1]], axis=1)
        u = np.concatenate([u, u[:rest][::-1]], axis=0)
        v = np.concatenate([v, one - v[:rest][::-1]], axis=0)
    return u, v, inside


def _render_reference(
    rgb: np.ndarray, depth: np.ndarray, curve: lens.RadialLens, yaw_deg: float, fov_deg: float, render_size: int
) -> tuple[np.ndarray, np.ndarray]:
    """The published generator's steps at render_size² (float64), before any resize."""
    h, w = depth.shape
    rgb = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb
    pano = np.concatenate([rgb.astype(np.float64), depth.astype(np.float64)[..., None]], axis=-1)
    # 1. rotate the panorama by the yaw, bilinearly for RGB and depth alike; u wraps, then the column clamps
    u_grid = (np.arange(w) + 0.5) / w + yaw_deg / 360.0
    v_grid = (np.arange(h) + 0.5) / h
    vv, uu = np.meshgrid(v_grid, u_grid, indexing="ij")
    with np.errstate(invalid="ignore"):  # inf depth times a zero weight
        rotated = panorama_lookup(pano, uu, vv, order=1, wrap=False)
    # 2-5. table inverse, rays, lookup with edge replication
    rays, inside = _camera_rays(curve, float(fov_deg), int(render_size), "table")
    u, v = _directions_to_uv(rays)
    fish_rgb = panorama_lookup(rotated[..., :3], u, v, order=1, wrap=False)
    fish_depth = panorama_lookup(rotated[..., 3], u, v, order=0, wrap=False)
    fish_rgb[~inside] = 0.0
    fish_depth[~inside] = 0.0
    return fish_rgb, fish_depth
