"""Bilinear sampling of one image at arbitrary pixel coordinates (docs/reference.md#sample-grid).

Convention: an image (H, W, C) has its pixel centres at integer coordinates (row, col), row 0..H-1 going
down and col 0..W-1 going right. A coordinate between centres is interpolated bilinearly from its four
surrounding pixels; every tap that falls outside the image contributes zero. This is PyTorch's
``grid_sample(mode="bilinear", padding_mode="zeros", align_corners=True)`` once the caller has mapped
normalised coordinates u in [-1, 1] to pixels with ``(u + 1) / 2 * (size - 1)``.

The functions handle one image; batch them with ``jax.vmap``.

Form: the four taps are four separate gathers of whole C-channel rows of a (H*W, C) view on clipped indices,
weighted by a validity mask and added, because one gather of the 4 taps followed by a reduction over the tap axis
hits a slow XLA:CPU fusion (docs/performance.md#slow-reduce-fusion). `bilinear_rc` takes row and column
separately so that a caller computing them (`sampling.sample_polar`) gets one fused loop. The variants tried and
the timings are in docs/performance.md#bilinear-gather. This module is the default: the portable, fusable,
shardable implementation and the reference of the opt-in compiled kernel (`darswin_jax.native`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["bilinear", "bilinear_rc"]


def check_image(image: jax.Array, name: str) -> None:
    """ValueError naming `name` unless `image` is a non-empty floating-point (H, W, C) array."""
    if image.ndim != 3:
        raise ValueError(f"{name}: image must have shape (H, W, C), got shape {tuple(image.shape)}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"{name}: image is empty, shape {tuple(image.shape)}")
    if not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"{name}: image must be a floating-point array, got dtype {image.dtype}")


def _check_coords(coords: jax.Array, name: str, what: str = "coords") -> None:
    if not jnp.issubdtype(coords.dtype, jnp.floating):
        raise ValueError(f"{name}: {what} must be a floating-point array, got dtype {coords.dtype}")


def _row_gather(flat: jax.Array, index: jax.Array) -> jax.Array:
    """flat (N, C), index (...) int32 known to lie in [0, N) → (..., C)."""
    return flat.at[index].get(mode="promise_in_bounds", unique_indices=False)


def bilinear(image: jax.Array, coords: jax.Array) -> jax.Array:
    """Sample ``image`` (H, W, C) bilinearly at ``coords`` (..., 2) = (row, col) px → (..., C).

    Pixel centres are at integers; taps outside the image count as zero (so a coordinate one pixel or more
    outside the image gives exactly zero, and one on the border row gives half the border value at the
    half-way point). Differentiable in ``image`` (and, almost everywhere, in ``coords``).
    """
    image = jnp.asarray(image)
    coords = jnp.asarray(coords)
    check_image(image, "bilinear")
    if coords.ndim < 1 or coords.shape[-1] != 2:
        raise ValueError(
            f"bilinear: coords must have shape (..., 2) holding (row, col), got shape {tuple(coords.shape)}"
        )
    _check_coords(coords, "bilinear")
    return bilinear_rc(image, coords[..., 0], coords[..., 1])


def bilinear_rc(image: jax.Array, row: jax.Array, col: jax.Array) -> jax.Array:
    """`bilinear` with the row and column coordinates as two arrays of the same shape (..., ) → (..., C).

    Callers that compute the coordinates (e.g. `sampling.sample_polar`) pass them separately: XLA:CPU then fuses
    their computation into the gather loop instead of writing and re-reading a (..., 2) coordinate array.
    """
    image, row, col = jnp.asarray(image), jnp.asarray(row), jnp.asarray(col)
    check_image(image, "bilinear_rc")
    _check_coords(row, "bilinear_rc", "row")
    _check_coords(col, "bilinear_rc", "col")
    if row.shape != col.shape:
        raise ValueError(f"bilinear_rc: row and col must have the same shape, got {row.shape} and {col.shape}")
    height, width, channels = image.shape
    dtype = jnp.result_type(image.dtype, row.dtype, col.dtype)
    # Clamping to [-1, size] changes no value: beyond it both taps of that axis are outside the image
    # (weight zero either way), and it keeps the int32 conversion below safe for huge or infinite inputs.
    row = jnp.clip(row.astype(dtype), -1.0, float(height))
    col = jnp.clip(col.astype(dtype), -1.0, float(width))
    row0f = jnp.floor(row)
    col0f = jnp.floor(col)
    frac_row = row - row0f
    frac_col = col - col0f
    row0 = row0f.astype(jnp.int32)
    col0 = col0f.astype(jnp.int32)
    row1 = row0 + 1
    col1 = col0 + 1

    # Per-axis weights with the validity of each tap folded in.
    # After the clamp row0 lies in [-1, H] and row1 = row0 + 1 in [0, H + 1] (likewise for columns).
    w_row0 = jnp.where((row0 >= 0) & (row0 <= height - 1), 1.0 - frac_row, 0.0).astype(dtype)
    w_row1 = jnp.where(row1 <= height - 1, frac_row, 0.0).astype(dtype)
    w_col0 = jnp.where((col0 >= 0) & (col0 <= width - 1), 1.0 - frac_col, 0.0).astype(dtype)
    w_col1 = jnp.where(col1 <= width - 1, frac_col, 0.0).astype(dtype)
    # Clipped indices: an invalid tap reads some in-bounds pixel and is multiplied by a zero weight.
    base0 = jnp.clip(row0, 0, height - 1) * width
    base1 = jnp.clip(row1, 0, height - 1) * width
    c0 = jnp.clip(col0, 0, width - 1)
    c1 = jnp.clip(col1, 0, width - 1)

    flat = image.reshape(height * width, channels).astype(dtype)
    out = _row_gather(flat, base0 + c0) * (w_row0 * w_col0)[..., None]
    out = out + _row_gather(flat, base0 + c1) * (w_row0 * w_col1)[..., None]
    out = out + _row_gather(flat, base1 + c0) * (w_row1 * w_col0)[..., None]
    out = out + _row_gather(flat, base1 + c1) * (w_row1 * w_col1)[..., None]
    return out
