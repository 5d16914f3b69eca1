"""Exact k-nearest-neighbour tables from image pixels to polar samples, and the unprojection (SPEC §4).

Pixel (row, col) of an S x S image sits at ((row − c), (col − c)) px from the centre, c = (S − 1)/2; sample
(i, k) of the polar grid at r_i · (cos φ_k, sin φ_k) px (``sampling.polar_grid``). The published model
normalises both by S/2, which changes no distance order. Each pixel takes its k nearest samples (Euclidean);
the flat sample index is i · N_φ + k and the pixel index row · S + col.

The search is analytic, not brute force. For a pixel at polar coordinates (ρ, α):

1. a *window* of candidate samples: 2R consecutive rings around ρ (found by ``searchsorted`` over the ring
   radii) times 2A + 1 consecutive azimuths around α (rounded to the azimuth step); the k nearest
   candidates by ``top_k``;
2. a *certificate* that no sample outside the window is closer than the k-th candidate. A sample on a ring
   outside the window is at least |r_j − ρ| away (the nearest such ring bounds it). A sample whose azimuth
   lies outside the window is off by at least Δ = (A + ½)·Δφ in angle, so it lies in the closed set of
   points t·u(β), 0 ≤ t ≤ r_max, |β − α| ≥ Δ, whose nearest point to the pixel lies on one of the two
   boundary segments t·u(α ± Δ); that distance is a lower bound. The certificate holds when the k-th
   candidate distance is at most both bounds (less a slack for float32 rounding);
3. a *fallback* for the pixels whose certificate fails (few or none for the shipped grids; e.g. the
   pixels next to the centre, where the window spans a tiny angle): an exact brute-force search over all
   samples, for a fixed number of such pixels at a time, looping until none is left.

Every step is exact, so the table is exact whatever the grid (ties may resolve either way). Everything is
jnp: it runs under ``jax.jit`` with ξ traced and maps over a batch of ξ with ``jax.vmap``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from darswin_jax import sampling

__all__ = ["knn_table", "knn_search", "unproject"]

# Window half-sizes: 2R rings (R below ρ and R from ρ outwards) and 2A + 1 azimuths. R must be >= k so that
# k consecutive rings on either side are in the window (4 samples can lie on 4 rings at one azimuth where
# the rings are dense, e.g. the rim at ξ = 1).
_RING_HALF = 4
_AZ_HALF = 3
# Pixels whose certificate fails are searched exhaustively this many at a time.
_FALLBACK_CHUNK = 16
# Slack (px) taken off the lower bounds: covers the float32 rounding of the sample positions and distances.
_SLACK_PX = 1e-4
_SLACK_RAD = 1e-6  # rad, the float32 rounding of atan2 and of the azimuth products


def _pixel_offsets(image_size: int) -> np.ndarray:
    """(S², 2) float32 px offsets (row, col) of the pixel centres from the image centre, row-major."""
    c = (image_size - 1) / 2
    rows, cols = np.meshgrid(np.arange(image_size) - c, np.arange(image_size) - c, indexing="ij")
    return np.stack([rows.ravel(), cols.ravel()], axis=-1).astype(np.float32)


def _sq_dist(points: jax.Array, samples: jax.Array) -> jax.Array:
    """points (P, 2), samples (P, Q, 2) → (P, Q) squared distances."""
    d = samples - points[:, None, :]
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]


def _brute_force(points: jax.Array, flat_grid: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """points (P, 2), flat_grid (N, 2) → (P, k) squared distances and indices of the k nearest."""
    d = points[:, None, :] - flat_grid[None, :, :]
    d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    neg, idx = lax.top_k(-d2, k)
    return -neg, idx.astype(jnp.int32)


def _window_search(grid, radii, points, k):
    """Window candidates + top_k + certificate: (P, k) d2, (P, k) idx, (P,) certified."""
    num_rings, num_az, _ = grid.shape
    ring_half = min(max(_RING_HALF, k), num_rings // 2) if num_rings >= 2 else 0
    ring_count = min(2 * ring_half, num_rings) if num_rings >= 2 else 1
    az_half = min(_AZ_HALF, (num_az - 1) // 2)
    az_count = 2 * az_half + 1
    if ring_count * az_count < k:
        ring_count, az_count, az_half = num_rings, num_az, 0  # degenerate tiny grid: window = everything
    flat_grid = grid.reshape(num_rings * num_az, 2)
    dtype = grid.dtype
    points = points.astype(dtype)
    radii = radii.astype(dtype)

    rho = jnp.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2)  # [P]
    alpha = jnp.arctan2(points[:, 1], points[:, 0])  # [P], φ = 0 points along +row
    step = 2 * math.pi / num_az
    k0 = jnp.round(alpha / step).astype(jnp.int32)  # nearest azimuth (mod N_φ)
    i0 = jnp.searchsorted(radii, rho, side="left").astype(jnp.int32)  # first ring with r >= ρ
    start = jnp.clip(i0 - ring_half, 0, num_rings - ring_count)  # [P]

    rings = start[:, None] + jnp.arange(ring_count, dtype=jnp.int32)[None, :]  # [P, R2]
    az = jnp.mod(k0[:, None] + jnp.arange(-az_half, az_half + 1, dtype=jnp.int32)[None, :], num_az)  # [P, A2]
    cand = (rings[:, :, None] * num_az + az[:, None, :]).reshape(points.shape[0], -1)  # [P, Q]
    pos = flat_grid.at[cand].get(mode="promise_in_bounds")  # [P, Q, 2]
    d2 = _sq_dist(points, pos)
    neg, sel = lax.top_k(-d2, k)
    best_d2 = -neg
    best_idx = jnp.take_along_axis(cand, sel, axis=1)

    # Certificate: lower bounds on the distance of every sample outside the window.
    # f(t, c) = |P − t·u|² for a point at radius t on a ray at angle offset arccos(c) from the pixel.
    def seg2(lo, hi, cos_d):
        t = jnp.clip(rho * cos_d, lo, hi)  # nearest point of the radial segment [lo, hi]
        return jnp.maximum(rho * rho + t * t - 2.0 * rho * t * cos_d, 0.0)

    inf = jnp.asarray(jnp.inf, dtype)
    r_max = radii[-1]
    # (a) Azimuth inside the window, ring outside it: the angle offset is at least that of the nearest
    # window azimuth k0, and the radius lies in [0, r_{start-1}] or [r_stop, r_max].
    offset0 = jnp.abs(alpha - k0.astype(dtype) * step)  # |α − φ_k0| <= Δφ/2 (no wrap: both in [-π, π])
    cos0 = jnp.cos(jnp.maximum(offset0 - _SLACK_RAD, 0.0))
    stop = start + ring_count
    below = jnp.where(start > 0, seg2(0.0, radii[jnp.maximum(start - 1, 0)], cos0), inf)
    above = jnp.where(stop < num_rings, seg2(radii[jnp.minimum(stop, num_rings - 1)], r_max, cos0), inf)
    bound2 = jnp.minimum(below, above)
    # (b) Azimuth outside the window: the angle offset is at least (A + 1/2)·Δφ, any radius in [0, r_max].
    delta = (az_half + 0.5) * step - _SLACK_RAD
    if az_count < num_az and delta < math.pi:
        bound2 = jnp.minimum(bound2, seg2(0.0, r_max, math.cos(delta)))
    bound = jnp.sqrt(bound2) - _SLACK_PX
    ok = (bound > 0) & (best_d2[:, -1] <= bound * bound)
    return best_d2, best_idx.astype(jnp.int32), ok


def knn_search(
    grid: jax.Array, radii: jax.Array, points: jax.Array, *, k: int = 4
) -> tuple[jax.Array, jax.Array]:
    """Exact k nearest polar samples of each point.

    grid (N_r, N_φ, 2): sample offsets r_i · (cos φ_k, sin φ_k) (row, col), azimuths φ_k = 2πk/N_φ;
    radii (N_r,): r_i, non-decreasing, r_0 >= 0; points (P, 2) in the same units.
    Returns (d2, idx): (P, k) squared distances (ascending) and int32 flat sample indices i · N_φ + k.
    """
    num_rings, num_az, _ = grid.shape
    if k > num_rings * num_az:
        raise ValueError(f"k={k} exceeds the number of samples {num_rings * num_az}")
    points = points.astype(grid.dtype)
    flat_grid = grid.reshape(num_rings * num_az, 2)
    best_d2, best_idx, ok = _window_search(grid, radii, points, k)

    # Fallback: exhaustive search for the uncertified points, _FALLBACK_CHUNK at a time.
    num_points = points.shape[0]
    chunk = min(_FALLBACK_CHUNK, num_points)

    def cond(state):
        return jnp.any(~state[0])

    def body(state):
        done, out_d2, out_idx = state
        (todo,) = jnp.nonzero(~done, size=chunk, fill_value=num_points)
        valid = todo < num_points
        safe = jnp.minimum(todo, num_points - 1)
        bd2, bidx = _brute_force(points[safe], flat_grid, k)
        target = jnp.where(valid, todo, num_points)  # out-of-range rows are dropped by the scatter
        out_d2 = out_d2.at[target].set(bd2, mode="drop")
        out_idx = out_idx.at[target].set(bidx, mode="drop")
        done = done.at[target].set(True, mode="drop")
        return done, out_d2, out_idx

    _, best_d2, best_idx = lax.while_loop(cond, body, (ok, best_d2, best_idx))
    return best_d2, best_idx


def knn_table(
    xi,
    *,
    k: int = 4,
    image_size: int = 64,
    spacing: str = "g",
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = 175.0,
    return_distances: bool = False,
    **grid_options,
):
    """Exact k-NN table of lens ξ: (image_size², k) int32 flat sample indices i · N_φ + k, nearest first.

    Pixel row · S + col takes the k samples of ``sampling.polar_grid(xi, ...)`` nearest to its centre (every
    pixel, also those outside the fisheye circle). With ``return_distances=True`` it also returns their
    squared distances in the published model's normalised units ((px / (S/2))²), shape (S², k) float32.
    Pure jnp: jit with ξ traced, ``jax.vmap`` over a batch of ξ.
    """
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if not isinstance(image_size, (int, np.integer)) or image_size < 1:
        raise ValueError(f"image_size must be a positive integer, got {image_size!r}")
    xi = jnp.asarray(xi)
    if xi.ndim != 0:
        raise ValueError(f"knn_table takes one lens: xi must be a scalar, got shape {xi.shape}; vmap over a batch")
    options = dict(
        spacing=spacing,
        radius_cuts=radius_cuts,
        azimuth_cuts=azimuth_cuts,
        samples_per_patch=samples_per_patch,
        fov_deg=fov_deg,
        **grid_options,
    )
    grid = sampling.polar_grid(xi, image_size=image_size, **options)
    radii = sampling.ring_radii(
        xi,
        spacing=spacing,
        num_rings=grid.shape[0],
        fov_deg=fov_deg,
        image_size=image_size,
        **{key: v for key, v in grid_options.items() if key in ("inverse", "params")},
    )
    points = jnp.asarray(_pixel_offsets(image_size))
    d2, idx = knn_search(grid, radii, points, k=k)
    if return_distances:
        return idx, d2 / (image_size / 2) ** 2
    return idx


def unproject(features: jax.Array, table: jax.Array) -> jax.Array:
    """Mean of the k tabled samples per pixel: features (N_samples, C), table (P, k) int → (P, C).

    Differentiable in ``features``. The k taps are k separate row gathers added up (a gather followed by a
    reduction over the tap axis hits a slow XLA:CPU fusion, jax issue 37465). Batch it with ``jax.vmap``.
    """
    features = jnp.asarray(features)
    table = jnp.asarray(table)
    if features.ndim != 2:
        raise ValueError(f"unproject: features must have shape (N_samples, C), got shape {features.shape}")
    if table.ndim != 2:
        raise ValueError(f"unproject: table must have shape (P, k), got shape {table.shape}")
    if not jnp.issubdtype(table.dtype, jnp.integer):
        raise ValueError(f"unproject: table must hold integer sample indices, got dtype {table.dtype}")
    k = table.shape[1]
    table = table.astype(jnp.int32)
    out = features.at[table[:, 0]].get(mode="promise_in_bounds")
    for j in range(1, k):
        out = out + features.at[table[:, j]].get(mode="promise_in_bounds")
    return out * jnp.asarray(1.0 / k, features.dtype)
