"""Depth metrics (docs/reference.md#evaluation): per image over its valid pixels, then averaged over images; as
measured (metric depth) and after per-image median scaling (the scale-aware scores of monocular benchmarks).

A leaf module (numpy and JAX only), so that the data package's image-blind floor, the training loss and the
evaluation share one definition.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "MEDIAN_METRIC_NAMES",
    "MEDIAN_SUFFIX",
    "METRIC_NAMES",
    "SILOG_LAMBDA",
    "check_depth_shapes",
    "depth_metrics",
    "evaluation_metrics",
    "masked_median",
    "mean_metrics",
    "median_scale",
    "valid_pixels",
]

# λ of the scale-invariant log loss and metric: the published trainer's value (docs/reference.md#training).
SILOG_LAMBDA = 0.85

# The order of metrics.csv / metrics.json columns (after xi). log10 and silog are extras of the published script.
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "log10", "silog")
# The same metrics after per-image median scaling (`depth_metrics(..., scale="median")`), named with this suffix in
# `evaluation_metrics` and in metrics.csv / metrics.json, after the metric ones: abs_rel_med, ..., silog_med.
MEDIAN_SUFFIX = "_med"
MEDIAN_METRIC_NAMES = tuple(name + MEDIAN_SUFFIX for name in METRIC_NAMES)
# Predictions are clamped to this before ratios and logs (a depth head may output 0).
_MIN_PRED = 1e-24


def _as_bhw(x: jax.Array, name: str) -> jax.Array:
    """(B, H, W) or (B, H, W, 1) → (B, H, W)."""
    if x.ndim == 4:
        if x.shape[-1] != 1:
            raise ValueError(f"{name} must be (B, H, W) or (B, H, W, 1), got shape {tuple(x.shape)}")
        x = x[..., 0]
    if x.ndim != 3:
        raise ValueError(f"{name} must be (B, H, W) or (B, H, W, 1), got shape {tuple(x.shape)}")
    return x


def check_depth_shapes(pred: jax.Array, target: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """pred, target and mask as (B, H, W), checked to share one shape (ValueError naming the shapes)."""
    pred, target, mask = _as_bhw(pred, "pred"), _as_bhw(target, "target"), _as_bhw(mask, "mask")
    if not pred.shape == target.shape == mask.shape:
        raise ValueError(
            f"pred, target and mask must have one shape, got {tuple(pred.shape)}, {tuple(target.shape)}, "
            f"{tuple(mask.shape)}"
        )
    return pred, target, mask


def valid_pixels(target: jax.Array, mask: jax.Array) -> jax.Array:
    """The pixels the loss and the metrics use: V = mask & (target > 0), as the published code does."""
    return jnp.logical_and(mask.astype(bool), target > 0)


def masked_median(x: jax.Array, valid: jax.Array) -> jax.Array:
    """The median of each image of `x` (B, H, W) over its `valid` pixels → (B,), jit-able. A true median, as
    `np.median` computes it: the middle value of an odd count, the mean of the two middle values of an even one.
    NaN for an image without valid pixels."""
    b = x.shape[0]
    valid = valid.reshape(b, -1)
    ordered = jnp.sort(jnp.where(valid, x.reshape(b, -1), jnp.inf), axis=1)  # valid values first, ascending
    n = jnp.sum(valid, axis=1, dtype=jnp.int32)
    low = jnp.take_along_axis(ordered, jnp.maximum((n - 1) // 2, 0)[:, None], axis=1)[:, 0]
    high = jnp.take_along_axis(ordered, (n // 2)[:, None], axis=1)[:, 0]
    return jnp.where(n > 0, (low + high) / 2, jnp.nan)


def median_scale(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Per-image ratio of medians s = median(target) / median(pred) over the valid pixels V = mask & (target > 0)
    → (B,) float32, jit-able (shapes as `depth_metrics`; pred clamped at 1e-24 as there). pred · s is the
    median-scaled prediction of monocular depth benchmarks: its median over V is the target's. NaN for an image
    without valid pixels."""
    pred, target, mask = check_depth_shapes(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask))
    valid = valid_pixels(target, mask)
    p = jnp.maximum(pred.astype(jnp.float32), _MIN_PRED)
    return (masked_median(target.astype(jnp.float32), valid) / masked_median(p, valid)).astype(jnp.float32)


def depth_metrics(pred: jax.Array, target: jax.Array, mask: jax.Array, *, scale: str = "none") -> dict[str, jax.Array]:
    """Per-image depth metrics over the valid pixels V = mask & (target > 0).

    pred, target: (B, H, W) or (B, H, W, 1), metres; mask: the same shape, bool.
    scale: "none" (default): the prediction as it is (metric depth, the published evaluation); "median": each image's
    prediction multiplied by its `median_scale` first (median(target) / median(pred) over V), which removes the
    absolute scale a monocular model cannot know; the result then also holds ``median_scale`` (B,).
    Returns a dict of (B,) float32 arrays keyed abs_rel, sq_rel, rmse, rmse_log, delta1, delta2, delta3, log10, silog,
    plus ``n_valid`` (B,) int32. δ_t is the fraction with max(p/t, t/p) < 1.25^t (strict).
    An image without valid pixels has NaN metrics and n_valid 0: average with `mean_metrics`, which skips it.
    """
    if scale not in ("none", "median"):
        raise ValueError(f"scale must be 'none' or 'median', got {scale!r}")
    pred, target, mask = check_depth_shapes(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask))
    valid = valid_pixels(target, mask)
    w = valid.astype(jnp.float32)
    n = jnp.sum(w, axis=(1, 2))
    empty = n == 0
    p = jnp.maximum(pred, _MIN_PRED)
    if scale == "median":
        s = median_scale(pred, target, mask)
        p = p * jnp.where(empty, 1.0, s)[:, None, None]
    # Replace invalid pixels by 1 so that divisions and logs stay finite; they carry zero weight.
    p = jnp.where(valid, p, 1.0)
    t = jnp.where(valid, target, 1.0)

    def mean(x: jax.Array) -> jax.Array:
        return jnp.sum(x * w, axis=(1, 2)) / jnp.maximum(n, 1.0)

    ratio = jnp.maximum(p / t, t / p)
    dl = jnp.log(p) - jnp.log(t)
    err = p - t
    out = {
        "abs_rel": mean(jnp.abs(err) / t),
        "sq_rel": mean(err * err / t),
        "rmse": jnp.sqrt(mean(err * err)),
        "rmse_log": jnp.sqrt(mean(dl * dl)),
        "delta1": mean((ratio < 1.25).astype(jnp.float32)),
        "delta2": mean((ratio < 1.25**2).astype(jnp.float32)),
        "delta3": mean((ratio < 1.25**3).astype(jnp.float32)),
        "log10": mean(jnp.abs(jnp.log10(p) - jnp.log10(t))),
        "silog": jnp.sqrt(jnp.maximum(mean(dl * dl) - SILOG_LAMBDA * mean(dl) ** 2, 0.0)),
    }
    out = {k: jnp.where(empty, jnp.nan, v).astype(jnp.float32) for k, v in out.items()}
    out["n_valid"] = n.astype(jnp.int32)
    if scale == "median":
        out["median_scale"] = s
    return out


_median_scaled_metrics = jax.jit(functools.partial(depth_metrics, scale="median"))


def evaluation_metrics(pred: jax.Array, target: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
    """What the evaluation reports per image: `depth_metrics` as measured (keys METRIC_NAMES), the same after median
    scaling (keys MEDIAN_METRIC_NAMES: abs_rel_med, ..., silog_med), ``median_scale`` and ``n_valid``. Average with
    `mean_metrics`. The metric scores are computed op by op as they always were (compiled, XLA would round log10
    and SILog differently in the last float32 bit, changing the published CSVs' digits), the median-scaled ones
    compiled (the per-image sorts)."""
    out = depth_metrics(pred, target, mask)
    scaled = _median_scaled_metrics(pred, target, mask)
    out.update({name + MEDIAN_SUFFIX: scaled[name] for name in METRIC_NAMES})
    out["median_scale"] = scaled["median_scale"]
    return out


def mean_metrics(per_image: Mapping[str, np.ndarray | jax.Array]) -> dict[str, float]:
    """Average per-image metrics (from one or several `depth_metrics` or `evaluation_metrics` calls, concatenated)
    over the images that have valid pixels, as the published evaluation does. Returns Python floats keyed as those
    of METRIC_NAMES and MEDIAN_METRIC_NAMES that `per_image` holds, plus ``n_images`` (images that counted). With no
    such image every metric is NaN and n_images is 0."""
    n_valid = np.asarray(per_image["n_valid"])
    keep = n_valid > 0
    result: dict[str, float] = {}
    for name in (*METRIC_NAMES, *MEDIAN_METRIC_NAMES):
        if name in per_image:
            values = np.asarray(per_image[name], dtype=np.float64)[keep]
            result[name] = float(values.mean()) if values.size else float("nan")
    result["n_images"] = int(keep.sum())
    return result
