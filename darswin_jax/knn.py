"""Exact k-nearest-neighbour tables from image pixels to polar samples, and the unprojection (docs/reference.md#k-nn).

Pixel (row, col) of an S x S image sits at (row − c, col − c) px from the centre, c = (S − 1)/2; sample (i, j)
of the polar grid at r_i · (cos φ_j, sin φ_j) px, φ_j = 2πj/N_φ (``sampling.polar_grid``). The published model
divides both by S/2, which changes no distance order. Each pixel takes its k nearest samples (Euclidean); the
flat sample index is i · N_φ + j and the pixel index row · S + col.

The search is analytic and exact. For a pixel P at polar coordinates (ρ, α):

* Azimuths. On any one ring the distance to P grows with the angle between φ_j and α (|P − r·u(φ)|² =
  ρ² + r² − 2ρr·cos(φ − α)). With j0 the azimuth nearest to α and s the side α lies on, the azimuths in
  order of growing angle are j0, j0 + s, j0 − s, j0 + 2s, ... (the same order on every ring), so only the
  first k of them can be among the k nearest: every later sample of a ring has k samples of that ring at
  least as close.
* Outer rings. At a fixed azimuth the distance grows with r once r >= ρ·cos(φ − α), in particular for
  every ring with r >= ρ. So only the first k rings with r_i >= ρ (from ``searchsorted``) can contribute:
  every farther ring has k rings at the same azimuth at least as close.
* Inner rings. The window takes the R rings below ρ. A sample on any ring further in has radius <= r_b,
  the largest radius below the window, and an angle to α of at least δ0 = |α − φ_j0|; it is therefore at
  least as far as the nearest point of the segment {t·u(α + δ0): 0 <= t <= r_b}. When the k-th candidate
  is no farther than that bound (less a slack for float32 rounding), the window result is certified exact.

Together: every sample outside the window either has k samples at least as close that come earlier in
the azimuth or the outward ring order (so, by induction on that order, k samples of the window at least as
close), or lies inside r_b and is no closer than the certified bound; the window's k nearest are the k
nearest of the grid (ties may resolve either way).

The window is (R + k) rings x k azimuths (32 candidates for k = 4), and since every ring's candidates come
sorted, the k nearest are found by a merge network (no sort, no top_k). Pixels whose certificate fails
(none on the published grids; e.g. some when R = 0) are then searched over every ring (N_r x k candidates,
still exact by the first two points), a fixed number of pixels at a time in a ``lax.while_loop`` that runs
zero times when every pixel is certified.

Positions are formed as the float32 products r_i · cos φ_j, as ``sampling.polar_grid`` forms them (XLA may
fuse a product into the subtraction that follows and skip its rounding, which moves a sample by at most one
float32 ulp, ~4e-6 px: only exact ties can change). Everything is jnp: jit with the lens (ξ or a
``lens.RadialLens``) traced, ``jax.vmap`` over a batch of lenses. ``knn_table_host`` runs the same search in numpy.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from darswin_jax import sampling
from darswin_jax.autodiff import hand_vjp
from darswin_jax.lens import DEFAULT_FOV_DEG, as_lens, lens_shape

__all__ = ["cell_table", "knn_search", "knn_search_host", "knn_table", "knn_table_host", "unproject"]

# Rings taken below ρ in the first pass (the k rings from ρ outwards are always taken).
_INNER_RINGS = 4
# Uncertified pixels are searched over every ring this many at a time.
_FALLBACK_CHUNK = 32
# Slacks for float32 rounding (px, rad): the bound must not exceed the true distance of any sample.
_SLACK_PX = 1e-4
_SLACK_RAD = 1e-6


def pixel_offsets(image_size: int) -> np.ndarray:
    """(S², 2) float32 px offsets (row, col) of the pixel centres from the image centre, row-major."""
    c = (image_size - 1) / 2
    rows, cols = np.meshgrid(np.arange(image_size) - c, np.arange(image_size) - c, indexing="ij")
    return np.stack([rows.ravel(), cols.ravel()], axis=-1).astype(np.float32)


# The (cos φ_j, sin φ_j) factors of the grid, shared with ``sampling.polar_grid`` so both form the same products.
azimuth_table = sampling.azimuth_table


# ---------------------------------------------------------------------------------------------------------
# Selection of the k smallest (value, index) pairs from rows that are each sorted ascending.


def _compare_exchange(d, i, a, b):
    """Order positions a < b of the lists d, i (of (P,) arrays) so that d[a] <= d[b]."""
    swap = d[b] < d[a]
    d[a], d[b] = jnp.where(swap, d[b], d[a]), jnp.where(swap, d[a], d[b])
    i[a], i[b] = jnp.where(swap, i[b], i[a]), jnp.where(swap, i[a], i[b])


def _merge_sorted(da, ia, db, ib):
    """The k smallest of two ascending k-lists, ascending (k a power of two): a bitonic half-merge."""
    k = len(da)
    d, i = [], []
    for t in range(k):
        take_a = da[t] <= db[k - 1 - t]
        d.append(jnp.where(take_a, da[t], db[k - 1 - t]))
        i.append(jnp.where(take_a, ia[t], ib[k - 1 - t]))
    # d is bitonic; a bitonic sorter of width k sorts it.
    half = k // 2
    while half >= 1:
        for start in range(0, k, 2 * half):
            for t in range(start, start + half):
                _compare_exchange(d, i, t, t + half)
        half //= 2
    return d, i


def _smallest_of_sorted_lists(rows, k: int):
    """rows: W pairs (d, i) of k-lists of (...) arrays, each ascending in d → the k smallest, as k-lists."""
    while len(rows) > 1:
        merged = [_merge_sorted(*rows[w], *rows[w + 1]) for w in range(0, len(rows) - 1, 2)]
        if len(rows) % 2:
            merged.append(rows[-1])
        rows = merged
    return rows[0]


# ---------------------------------------------------------------------------------------------------------
# The search.


def _azimuth_order(points: jax.Array, num_az: int, k: int):
    """Per point: ρ, the k azimuth indices in order of growing angle to the point (P, k), and that order's
    smallest angle δ0 (rad)."""
    rho = jnp.sqrt(points[:, 0] * points[:, 0] + points[:, 1] * points[:, 1])
    alpha = jnp.arctan2(points[:, 1], points[:, 0])  # φ = 0 points along +row, φ = 90° along +col
    t = alpha * (num_az / (2 * math.pi))
    j0 = jnp.round(t)
    frac = t - j0  # in [-1/2, 1/2]
    side = jnp.where(frac >= 0, 1, -1).astype(jnp.int32)
    order = np.array([0] + [m for n in range(1, k) for m in (n, -n)][: k - 1], np.int32)  # 0, 1, -1, 2, ...
    az = jnp.mod(j0.astype(jnp.int32)[:, None] + side[:, None] * order[None, :], num_az)
    delta0 = jnp.abs(frac) * (2 * math.pi / num_az)
    return rho, az, delta0


def _candidates(radii, cos_sin, points, rings, az):
    """Squared distances (P, W, k) and flat indices of the samples rings (P, W) x az (P, k)."""
    r = radii.at[rings].get(mode="promise_in_bounds")[:, :, None]  # [P, W, 1]
    cs = cos_sin.at[az].get(mode="promise_in_bounds")  # [P, k, 2]
    dx = points[:, None, None, 0] - r * cs[:, None, :, 0]
    dy = points[:, None, None, 1] - r * cs[:, None, :, 1]
    d2 = dx * dx + dy * dy
    idx = rings[:, :, None] * cos_sin.shape[0] + az[:, None, :]
    return d2, idx


def _window_network(radii, cos_sin, points, start, az, width, k):
    """The k nearest of the window rings start .. start + width − 1 x azimuths az (P, k), by the merge
    network on per-ring sorted lists. Works on (P,) rows throughout so that XLA:CPU fuses and vectorises
    it over the points; returns k-lists of (P,) d2 and idx (stacking them here would let XLA fuse the whole
    network into the stack and re-evaluate it for every output column: 10x slower)."""
    num_az = cos_sin.shape[0]
    px, py = points[:, 0], points[:, 1]
    cos = [cos_sin.at[az[:, t], 0].get(mode="promise_in_bounds") for t in range(k)]
    sin = [cos_sin.at[az[:, t], 1].get(mode="promise_in_bounds") for t in range(k)]
    rows = []
    for w in range(width):
        ring = start + w
        r = radii.at[ring].get(mode="promise_in_bounds")
        d2 = []
        for t in range(k):
            dx = px - r * cos[t]  # the float32 product r_i · cos φ_j, as in sampling.polar_grid
            dy = py - r * sin[t]
            d2.append(dx * dx + dy * dy)
        rows.append((d2, [ring * num_az + az[:, t] for t in range(k)]))
    return _smallest_of_sorted_lists(rows, k)


def _first_pass(radii, cos_sin, points, k, inner_rings):
    """The window search and its certificate: azimuth order (P, k), k-lists of (P,) d2 and idx, (P,) certified."""
    num_rings, num_az = radii.shape[0], cos_sin.shape[0]
    k_az = min(k, num_az)  # azimuths per ring that can matter
    k_out = min(k, num_rings)  # rings from ρ outwards that can matter
    width = min(inner_rings + k_out, num_rings)  # (width · k_az >= k always holds)

    rho, az, delta0 = _azimuth_order(points, num_az, k_az)
    i0 = jnp.searchsorted(radii, rho, side="left").astype(jnp.int32)  # first ring with r >= ρ
    start = jnp.clip(i0 - (width - k_out), 0, num_rings - width)  # window holds i0 .. i0 + k_out - 1
    if k_az == k and not k & (k - 1):
        best_d2, best_idx = _window_network(radii, cos_sin, points, start, az, width, k)
    else:  # fewer azimuths than k, or k not a power of two: top_k over the window
        rings = start[:, None] + jnp.arange(width, dtype=jnp.int32)[None, :]
        d2, idx = _top_k(*_candidates(radii, cos_sin, points, rings, az), k)
        best_d2, best_idx = [d2[:, t] for t in range(k)], [idx[:, t] for t in range(k)]
    best_idx = [i.astype(jnp.int32) for i in best_idx]

    # Certificate: every sample on a ring inside the window's inner edge (radius <= r_b) is at least
    # `bound` away. |P − t·u(α + δ)|² = (ρ − t)² + 4ρt·sin²(δ/2): no cancellation (ρ² + t² − 2ρt·cos δ
    # loses ~1e-4 px² in float32 near the rim, where the bound can be as small as that).
    delta = jnp.maximum(delta0 - _SLACK_RAD, 0.0)
    r_b = radii.at[jnp.maximum(start - 1, 0)].get(mode="promise_in_bounds")
    t = jnp.clip(rho * jnp.cos(delta), 0.0, r_b)
    half_sin = jnp.sin(0.5 * delta)
    bound2 = (rho - t) * (rho - t) + 4.0 * rho * t * half_sin * half_sin
    bound = jnp.sqrt(bound2) - _SLACK_PX
    certified = (start == 0) | ((bound > 0) & (best_d2[-1] <= bound * bound))
    return az, best_d2, best_idx, certified


def _check_search_args(radii, cos_sin, points, k):
    if radii.ndim != 1 or cos_sin.ndim != 2 or cos_sin.shape[1] != 2 or points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(
            f"knn_search: need radii (N_r,), cos_sin (N_phi, 2), points (P, 2); got shapes {radii.shape}, "
            f"{cos_sin.shape}, {points.shape}"
        )
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if k > radii.shape[0] * cos_sin.shape[0]:
        raise ValueError(f"k={k} exceeds the number of samples ({radii.shape[0]} x {cos_sin.shape[0]})")


def knn_search(
    radii: jax.Array,
    cos_sin: jax.Array,
    points: jax.Array,
    *,
    k: int = 4,
    inner_rings: int = _INNER_RINGS,
) -> tuple[jax.Array, jax.Array]:
    """Exact k nearest samples of a polar grid for each point.

    radii (N_r,): ring radii r_i, non-decreasing, >= 0. cos_sin (N_φ, 2): (cos φ_j, sin φ_j) of the evenly
    spaced azimuths φ_j = 2πj/N_φ (``azimuth_table``). points (P, 2): (row, col) in the units of the radii.
    The samples are r_i · cos_sin[j], formed as float32 products like ``sampling.polar_grid``.
    ``inner_rings``: rings below ρ in the first pass (a speed knob; any value >= 0 is exact).
    Returns (d2, idx): (P, k) squared distances, ascending, and int32 flat sample indices i · N_φ + j.
    """
    radii, cos_sin, points = jnp.asarray(radii), jnp.asarray(cos_sin), jnp.asarray(points)
    _check_search_args(radii, cos_sin, points, k)
    dtype = jnp.result_type(radii.dtype, cos_sin.dtype, points.dtype, jnp.float32)
    radii, cos_sin, points = radii.astype(dtype), cos_sin.astype(dtype), points.astype(dtype)
    num_rings, num_points = radii.shape[0], points.shape[0]
    az, best_d2, best_idx, certified = _first_pass(radii, cos_sin, points, k, inner_rings)

    # Fallback: every ring (x the k azimuths) for the uncertified points, _FALLBACK_CHUNK at a time.
    # The results stay k-lists of (P,) arrays through the loop (its carry is where XLA materialises the
    # network's outputs) and are stacked only after it.
    chunk = min(_FALLBACK_CHUNK, num_points)
    all_rings = jnp.broadcast_to(jnp.arange(num_rings, dtype=jnp.int32), (chunk, num_rings))

    def pending(state):
        return jnp.any(~state[0])

    def search_all_rings(state):
        done, out_d2, out_idx = state
        (todo,) = jnp.nonzero(~done, size=chunk, fill_value=num_points)
        safe = jnp.minimum(todo, num_points - 1)
        cd2, cidx = _candidates(radii, cos_sin, points[safe], all_rings, az[safe])
        fd2, fidx = _top_k(cd2, cidx, k)
        # Rows of the fill value fall out of range and are dropped.
        out_d2 = [o.at[todo].set(fd2[:, t], mode="drop") for t, o in enumerate(out_d2)]
        out_idx = [o.at[todo].set(fidx[:, t], mode="drop") for t, o in enumerate(out_idx)]
        done = done.at[todo].set(True, mode="drop")
        return done, out_d2, out_idx

    _, best_d2, best_idx = lax.while_loop(pending, search_all_rings, (certified, best_d2, best_idx))
    return jnp.stack(best_d2, axis=1), jnp.stack(best_idx, axis=1)


def _top_k(d2, idx, k):
    neg, sel = lax.top_k(-d2.reshape(d2.shape[0], -1), k)
    return -neg, jnp.take_along_axis(idx.reshape(idx.shape[0], -1), sel, axis=1).astype(jnp.int32)


def _check_table_args(name: str, lens, k, image_size, fov_deg) -> int:
    """Validate the arguments shared by `knn_table` and `knn_table_host`; → k as an int."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < 1:
        raise ValueError(f"image_size must be a positive integer, got {image_size!r}")
    if lens_shape(lens) != ():
        raise ValueError(f"{name} takes one lens, got a batch of shape {lens_shape(lens)}; vmap over a batch")
    as_lens(lens).check(fov_deg)  # concrete values only; under jit the caller owns the range
    return int(k)


def knn_table(
    lens,
    *,
    k: int = 4,
    image_size: int = 64,
    spacing: str = "g",
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = DEFAULT_FOV_DEG,
    return_distances: bool = False,
    **ring_options,
):
    """Exact k-NN table of a lens (ξ or a `lens.RadialLens`): (image_size², k) int32 flat sample indices i · N_φ + j,
    nearest first.

    Pixel row · S + col takes the k samples of ``sampling.polar_grid(xi, ...)`` (same options) nearest to its
    centre; every pixel gets neighbours, also those outside the fisheye circle. ``ring_options`` go to
    ``sampling.ring_radii`` (``inverse``, ``params``). With ``return_distances=True`` it returns
    (table, d2), d2 (S², k) float32 the squared distances in the published model's normalised units
    ((px / (S/2))²). Pure jnp: jit with the lens traced, ``jax.vmap`` over a batch of lenses.
    """
    k = _check_table_args("knn_table", lens, k, image_size, fov_deg)
    num_rings, num_az = sampling.grid_sizes(radius_cuts, azimuth_cuts, samples_per_patch)
    idx, d2 = _knn_table(
        lens, k, int(image_size), spacing, num_rings, num_az, float(fov_deg), tuple(sorted(ring_options.items()))
    )
    return (idx, d2) if return_distances else idx


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6, 7))
def _knn_table(lens, k, image_size, spacing, num_rings, num_az, fov_deg, ring_options):
    # Jitted so that a plain (eager) call costs one compile per configuration, not a dispatch per op.
    radii = sampling.ring_radii(
        lens, spacing=spacing, num_rings=num_rings, fov_deg=fov_deg, image_size=image_size, **dict(ring_options)
    )
    d2, idx = knn_search(radii, jnp.asarray(azimuth_table(num_az)), jnp.asarray(pixel_offsets(image_size)), k=k)
    return idx, d2 / (image_size / 2) ** 2


def cell_table(
    lens,
    *,
    image_size: int = 64,
    spacing: str = "g",
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = DEFAULT_FOV_DEG,
    **ring_options,
) -> jax.Array:
    """The polar cell of each pixel: (image_size², 4) int32 flat sample indices i · N_φ + j of the 2 x 2 samples
    (rings i0, i0 + 1; azimuths j0, j0 + 1 mod N_φ) whose ring radii and azimuths bracket the pixel centre.

    An alternative to `knn_table` for the unprojection (`ModelConfig.unproject="cell"`): the cell depends on the
    pixel's ray only through the ring and azimuth it falls between, so every lens gives a pixel the same mix of
    samples for the same ray (a pixel-space 4-NN takes 4 samples along one azimuth where rings crowd together and
    2 x 2 where they spread apart). Pixel centres sit at the data's convention (linspace(−1, 1), the FOV circle at
    radius image_size / 2 in grid units); pixels past the last ring take the outermost cell. Pure jnp: jit with ξ
    traced, `jax.vmap` over a batch of ξ.
    """
    _check_table_args("cell_table", lens, 4, image_size, fov_deg)
    num_rings, num_az = sampling.grid_sizes(radius_cuts, azimuth_cuts, samples_per_patch)
    return _cell_table(
        lens, int(image_size), spacing, num_rings, num_az, float(fov_deg), tuple(sorted(ring_options.items()))
    )


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _cell_table(lens, image_size, spacing, num_rings, num_az, fov_deg, ring_options):
    radii = sampling.ring_radii(
        lens, spacing=spacing, num_rings=num_rings, fov_deg=fov_deg, image_size=image_size, **dict(ring_options)
    )
    # Pixel centres in grid units: the border centres at ±image_size / 2 (`sampling.grid_to_pixels` inverted).
    off = jnp.asarray(pixel_offsets(image_size) * (image_size / (image_size - 1)))
    r = jnp.hypot(off[:, 0], off[:, 1])
    i1 = jnp.clip(jnp.searchsorted(radii, r, side="right"), 1, num_rings - 1)
    i0 = i1 - 1
    # φ = 0 points down the image (+row), φ = 90° to the right (+col), as `sampling.azimuths`.
    phi = jnp.mod(jnp.arctan2(off[:, 1], off[:, 0]), 2 * jnp.pi)
    j0 = jnp.floor(phi * (num_az / (2 * jnp.pi))).astype(jnp.int32) % num_az
    j1 = (j0 + 1) % num_az
    return jnp.stack([i0 * num_az + j0, i0 * num_az + j1, i1 * num_az + j0, i1 * num_az + j1], -1).astype(jnp.int32)


# ---------------------------------------------------------------------------------------------------------
# Host version (numpy only): the same search, for data loaders and as a second implementation.


def knn_search_host(radii, cos_sin, points, *, k: int = 4, inner_rings: int = _INNER_RINGS):
    """``knn_search`` in numpy: (d2, idx) (P, k) float64 / int32, distances in float64 of the float32 samples."""
    radii = np.asarray(radii, np.float32)
    cos_sin = np.asarray(cos_sin, np.float32)
    points = np.asarray(points, np.float64)
    _check_search_args(radii, cos_sin, points, k)
    num_rings, num_az = radii.shape[0], cos_sin.shape[0]
    k_az, k_out = min(k, num_az), min(k, num_rings)
    width = min(inner_rings + k_out, num_rings)

    rho = np.hypot(points[:, 0], points[:, 1])
    t = np.arctan2(points[:, 1], points[:, 0]) * (num_az / (2 * math.pi))
    j0 = np.round(t)
    side = np.where(t - j0 >= 0, 1, -1)
    order = np.array([0] + [m for n in range(1, k_az) for m in (n, -n)][: k_az - 1])
    az = np.mod(j0.astype(np.int64)[:, None] + side[:, None] * order[None, :], num_az)  # [P, k_az]
    delta0 = np.abs(t - j0) * (2 * math.pi / num_az)

    def nearest(sel, rings):  # rows sel of the points, candidate rings [len(sel), R] → k nearest
        pos = (radii[rings][:, :, None, None] * cos_sin[az[sel]][:, None, :, :]).astype(np.float64)  # f32 products
        d2 = ((pos - points[sel, None, None, :]) ** 2).sum(-1).reshape(len(sel), -1)
        idx = (rings[:, :, None] * num_az + az[sel][:, None, :]).reshape(len(sel), -1)
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if d2.shape[1] > k else np.tile(np.arange(k), (len(sel), 1))
        part = np.take_along_axis(part, np.argsort(np.take_along_axis(d2, part, 1), axis=1, kind="stable"), 1)
        return np.take_along_axis(d2, part, 1), np.take_along_axis(idx, part, 1)

    everyone = np.arange(len(points))
    start = np.clip(np.searchsorted(radii, rho, side="left") - (width - k_out), 0, num_rings - width)
    d2, idx = nearest(everyone, start[:, None] + np.arange(width)[None, :])
    # Certificate (see _first_pass), in float64.
    delta = np.maximum(delta0 - _SLACK_RAD, 0.0)
    r_b = radii[np.maximum(start - 1, 0)].astype(np.float64)
    tt = np.clip(rho * np.cos(delta), 0.0, r_b)
    bound = np.sqrt((rho - tt) ** 2 + 4.0 * rho * tt * np.sin(0.5 * delta) ** 2) - _SLACK_PX
    fallback = np.nonzero(~((start == 0) | ((bound > 0) & (d2[:, -1] <= bound * bound))))[0]
    for chunk in np.array_split(fallback, max(1, len(fallback) // 256)):
        if len(chunk):
            d2[chunk], idx[chunk] = nearest(chunk, np.broadcast_to(np.arange(num_rings), (len(chunk), num_rings)))
    return d2, idx.astype(np.int32)


def knn_table_host(
    lens,
    *,
    k: int = 4,
    image_size: int = 64,
    spacing: str = "g",
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = DEFAULT_FOV_DEG,
    return_distances: bool = False,
    **ring_options,
):
    """``knn_table`` computed on the host with numpy (one concrete lens): a numpy (S², k) int32 table."""
    k = _check_table_args("knn_table_host", lens, k, image_size, fov_deg)
    num_rings, num_az = sampling.grid_sizes(radius_cuts, azimuth_cuts, samples_per_patch)
    radii = np.asarray(
        sampling.ring_radii(
            lens, spacing=spacing, num_rings=num_rings, fov_deg=fov_deg, image_size=image_size, **ring_options
        )
    )
    d2, idx = knn_search_host(radii, azimuth_table(num_az), pixel_offsets(image_size), k=int(k))
    return (idx, (d2 / (image_size / 2) ** 2).astype(np.float32)) if return_distances else idx


def unproject(features: jax.Array, table: jax.Array) -> jax.Array:
    """Mean of the k tabled samples per pixel: features (N_samples, C), table (P, k) int → (P, C).

    Differentiable in ``features``. The k taps are k separate row gathers added up (a gather followed by a
    reduction over the tap axis hits a slow XLA:CPU fusion, jax issue 37465); the gradient is one scatter-add of
    all P·k rows into a single buffer (autodiff would build k buffers and sum them). Indices must lie in
    [0, N_samples). Batch it with ``jax.vmap``.
    """
    features = jnp.asarray(features)
    table = jnp.asarray(table)
    if features.ndim != 2:
        raise ValueError(f"unproject: features must have shape (N_samples, C), got shape {features.shape}")
    if table.ndim != 2:
        raise ValueError(f"unproject: table must have shape (P, k), got shape {table.shape}")
    if not jnp.issubdtype(table.dtype, jnp.integer):
        raise ValueError(f"unproject: table must hold integer sample indices, got dtype {table.dtype}")
    return _mean_of_rows(features, table.astype(jnp.int32))


@jax.custom_vjp
def _mean_of_rows(rows: jax.Array, index: jax.Array) -> jax.Array:
    """rows (N, C), index (P, k) int32 in [0, N) → (P, C): the mean of the k indexed rows.

    The one hand-written backward rule outside `models.ops` (which lists the others): it stays here because moving
    it would make this geometry module import the models. Its gain alone was not measured.
    """
    k = index.shape[-1]
    out = rows.at[index[:, 0]].get(mode="promise_in_bounds")
    for j in range(1, k):
        out = out + rows.at[index[:, j]].get(mode="promise_in_bounds")
    return out * jnp.asarray(1.0 / k, rows.dtype)


def _mean_of_rows_fwd(rows, index):
    return _mean_of_rows(rows, index), (index, rows.shape[0])


def _mean_of_rows_bwd(res, g):
    index, n = res
    k = index.shape[-1]
    upd = jnp.broadcast_to((g * (1.0 / k))[:, None, :], (*index.shape, g.shape[-1])).reshape(-1, g.shape[-1])
    d_rows = jnp.zeros((n, g.shape[-1]), g.dtype).at[index.reshape(-1)].add(upd, mode="promise_in_bounds")
    return d_rows, None


_mean_of_rows.defvjp(_mean_of_rows_fwd, _mean_of_rows_bwd)
_mean_of_rows = hand_vjp(_mean_of_rows)
