"""Bilinear sampling of one image at arbitrary pixel coordinates (docs/reference.md#sample-grid).

Convention: an image (H, W, C) has its pixel centres at integer coordinates (row, col), row 0..H-1 going
down and col 0..W-1 going right. A coordinate between centres is interpolated bilinearly from its four
surrounding pixels; every tap that falls outside the image contributes zero. This is PyTorch's
``grid_sample(mode="bilinear", padding_mode="zeros", align_corners=True)`` once the caller has mapped
normalised coordinates u in [-1, 1] to pixels with ``(u + 1) / 2 * (size - 1)``.

The functions handle one image; batch them with ``jax.vmap``.

Speed notes (XLA:CPU, jax 0.10): the four taps are four separate gathers of whole C-channel rows of a
(H*W, C) view on clipped indices, weighted by a validity mask and added. Written as one gather of the 4
taps followed by a reduction over the tap axis, XLA:CPU routes the reduction to a YNNPACK fusion that is
10-50x slower (jax issue 37465; docs/performance.md#slow-reduce-fusion). XLA:CPU then emits one loop that
computes the indices and weights of 8 samples at a time in SIMD registers and fetches the 4 x C tap values
with scalar loads. Coordinates passed as one (..., 2) array made XLA:CPU write them to memory in a loop of their
own and read them back; `bilinear_rc` takes row and column separately, so a caller that computes them
(`sampling.sample_polar`) gets one loop: 8 x 102,400 samples x 3 channels with their polar grid in 2.4-2.9 ms
on the 2-core CI machine (3.5-4.0 ms before), of which ~1.3 ms is the index and weight arithmetic alone.
Variants measured no faster: a zero-padded image without validity masks (also re-measured with the fused
coordinates), one gather of a precomputed 2 x 2 x C neighbourhood, 2 x 2 window slices, horizontal pairs packed
as complex64, channel-planar gathers, the polar grid's 90° symmetry with rotated images, precomputed indices.
The loop's machine code shows why: per 8 samples, 96 scalar loads each merged into a vector by an insert, ~115
shuffle-port operations, ~14 cycles a sample; XLA:CPU does not emit hardware gathers for it. `sample_polar` can
therefore run an opt-in compiled kernel on CPU (`darswin_jax.native`: AVX-512 / AVX2 gathers, ~2x faster); this
module is the default: the portable, fusable, shardable implementation and the kernel's reference.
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
