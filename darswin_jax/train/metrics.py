"""Depth metrics of the evaluation (docs/reference.md#evaluation): per image over its valid pixels, then averaged
over images."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax.train.losses import SILOG_LAMBDA, _check_shapes, valid_pixels

__all__ = ["METRIC_NAMES", "depth_metrics", "mean_metrics"]

# The order of metrics.csv / metrics.json columns (after xi). log10 and silog are extras of the published script.
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "log10", "silog")


def depth_metrics(pred: jax.Array, target: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
    """Per-image depth metrics over the valid pixels V = mask & (target > 0); no median scaling.

    pred, target: (B, H, W) or (B, H, W, 1), metres; mask: the same shape, bool.
    Returns a dict of (B,) float32 arrays keyed abs_rel, sq_rel, rmse, rmse_log, delta1, delta2, delta3, log10, silog,
    plus ``n_valid`` (B,) int32. δ_t is the fraction with max(p/t, t/p) < 1.25^t (strict).
    An image without valid pixels has NaN metrics and n_valid 0: average with `mean_metrics`, which skips it.
    """
    pred, target, mask = _check_shapes(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask))
    valid = valid_pixels(target, mask)
    w = valid.astype(jnp.float32)
    n = jnp.sum(w, axis=(1, 2))
    # Replace invalid pixels by 1 so that divisions and logs stay finite; they carry zero weight.
    p = jnp.where(valid, jnp.maximum(pred, 1e-24), 1.0)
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
    empty = n == 0
    out = {k: jnp.where(empty, jnp.nan, v).astype(jnp.float32) for k, v in out.items()}
    out["n_valid"] = n.astype(jnp.int32)
    return out


def mean_metrics(per_image: Mapping[str, np.ndarray | jax.Array]) -> dict[str, float]:
    """Average per-image metrics (from one or several `depth_metrics` calls, concatenated) over the images that
    have valid pixels, as the published evaluation does. Returns Python floats keyed as METRIC_NAMES, plus
    ``n_images`` (images that counted). With no such image every metric is NaN and n_images is 0."""
    n_valid = np.asarray(per_image["n_valid"])
    keep = n_valid > 0
    result: dict[str, float] = {}
    for name in METRIC_NAMES:
        if name in per_image:
            values = np.asarray(per_image[name], dtype=np.float64)[keep]
            result[name] = float(values.mean()) if values.size else float("nan")
    result["n_images"] = int(keep.sum())
    return result
