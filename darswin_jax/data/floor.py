"""The image-blind floor: what a depth predictor that ignores the image scores on a fixed-ξ test set.

The predictors are fitted on the training panoramas rendered at the test ξ (several random yaws each): the
best constant depth (the constant that maximises δ1 on the training renders, on a log grid; also the one that
minimises AbsRel), the per-pixel mean depth over the valid training pixels, and the per-pixel median (a
stronger blind baseline). All are scored on the test set with the package's metrics (`darswin_jax.metrics`:
per image over the valid pixels, averaged over images), as measured and median-scaled. A trained network must
clear these figures to show that it reads the image.

The scale-aware floor: the per-image median constant predicts, for each test image, the median of its own valid
target depth everywhere. It knows each image's scale and nothing else, so it is the best a scale-only predictor
can do and the floor for median-scaled scores (it is what any constant becomes after median scaling, and median
scaling leaves it as it is). The median-scaled per-pixel mean map is the other one: the training scenes' average
layout at each image's own scale.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import lens, lens_text
from darswin_jax._atomic import atomic_path
from darswin_jax.data.common import cache_dir
from darswin_jax.data.loader import render_sample
from darswin_jax.data.testsets import lens_key, test_set
from darswin_jax.metrics import depth_metrics, evaluation_metrics, masked_median, mean_metrics, valid_pixels

__all__ = [
    "FLOOR_PREDICTORS",
    "MEDIAN_FLOOR_PREDICTORS",
    "best_constant",
    "image_blind_floor",
    "per_image_median",
    "score",
]

# The blind predictors `image_blind_floor` scores, in the order evaluate.py draws them: beside the metric scores
# (FLOOR_PREDICTORS, their as-measured metrics) and beside the median-scaled ones (MEDIAN_FLOOR_PREDICTORS, their
# median-scaled metrics: the per-image median constant, which median scaling leaves unchanged, and the mean map).
FLOOR_PREDICTORS = ("constant", "per_pixel_mean")
MEDIAN_FLOOR_PREDICTORS = ("per_image_median", "per_pixel_mean")
_FLOOR_VERSION = 2  # 2: median-scaled scores and the per-image median constant


def score(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Mean per-image δ1 and AbsRel (and the other metrics) of `pred` (broadcast to target's (N, H, W)), as measured
    (abs_rel, ..., silog) and median-scaled (abs_rel_med, ..., silog_med; `metrics.evaluation_metrics`)."""
    pred = np.broadcast_to(np.asarray(pred, np.float32), target.shape)
    m = mean_metrics(evaluation_metrics(pred, target, mask))
    if m["n_images"] == 0:
        raise ValueError("no image has a valid pixel")
    return m


def per_image_median(target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The per-image median constant (module doc): each image (N, H, W) filled with the median of its valid target
    depth (`metrics.masked_median`, as `np.median`); an image without valid pixels with 1 (it is not scored)."""
    target = np.asarray(target, np.float32)
    med = np.asarray(masked_median(jnp.asarray(target), valid_pixels(jnp.asarray(target), jnp.asarray(mask))))
    med = np.where(np.isfinite(med), med, 1.0).astype(np.float32)
    return np.broadcast_to(med[:, None, None], target.shape)


@jax.jit
def _constant_scores(constants: jax.Array, depth: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
    """Mean per-image metrics of each constant prediction (K,) on (depth, mask) → dict of (K,) arrays."""

    def one(c):
        m = depth_metrics(jnp.full(depth.shape, c), depth, mask)
        keep = m["n_valid"] > 0
        return {k: jnp.sum(jnp.where(keep, m[k], 0.0)) / jnp.maximum(jnp.sum(keep), 1) for k in ("delta1", "abs_rel")}

    return jax.lax.map(one, constants)


def best_constant(depth: np.ndarray, mask: np.ndarray, metric: str) -> float:
    """The constant depth that is best for `metric` ("delta1": highest, "abs_rel": lowest) on (depth, mask): a
    log grid over [0.3, 8] m, then a finer one around the winner."""
    sign = -1.0 if metric == "delta1" else 1.0

    def best(candidates: np.ndarray) -> float:
        scores = np.asarray(_constant_scores(jnp.asarray(candidates, jnp.float32), depth, mask)[metric])
        return float(candidates[int(np.argmin(sign * scores))])

    coarse = best(np.exp(np.linspace(np.log(0.3), np.log(8.0), 50)))
    return best(coarse * np.exp(np.linspace(-0.08, 0.08, 33)))


def _cache_file(source, settings: dict, cache):
    key = getattr(source, "key", None)
    if key is None:
        return None
    blob = json.dumps({"source": key, "v": _FLOOR_VERSION, **settings}, sort_keys=True)
    return cache_dir(cache) / "floors" / f"floor_{hashlib.sha1(blob.encode()).hexdigest()[:16]}.json"


def image_blind_floor(
    source,
    *,
    xi: float | lens.RadialLens = 0.6,
    yaws_per_panorama: int = 4,
    seed: int = 0,
    size: int = 64,
    render_size: int = 512,
    cache: str | os.PathLike | None = None,
    use_cache: bool = True,
) -> dict[str, object]:
    """Fit the image-blind predictors on the training split at ξ and score them on the ξ test set (module doc).
    xi may be any one `lens.RadialLens` (a `UnifiedLens` is its ξ), rendered and keyed like its test set.

    → {"xi", "train_renders", "test_images", "constant_m", "constant": metrics, "constant_absrel_m",
    "constant_absrel", "per_pixel_mean", "per_pixel_median", "per_image_median", ...}, each metrics entry a dict
    with delta1, abs_rel, ... and their median-scaled delta1_med, abs_rel_med, ... Cached as JSON beside the test
    sets (by source key, ξ and settings).
    """
    if yaws_per_panorama < 1:
        raise ValueError(f"yaws_per_panorama must be >= 1, got {yaws_per_panorama}")
    xi = lens_key(xi)
    # A ξ keeps the key (and cache file) it always had; another lens is keyed by its text.
    which = dict(lens=lens_text.lens_spec(xi)) if isinstance(xi, lens.RadialLens) else dict(xi=round(float(xi), 6))
    settings = dict(**which, yaws=int(yaws_per_panorama), seed=int(seed), size=int(size),
                    render_size=int(render_size))  # fmt: skip
    path = _cache_file(source, settings, cache) if use_cache else None
    if path is not None and path.exists():
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            pass  # a corrupt cache entry is recomputed and rewritten
    rng = np.random.default_rng(seed)
    depths, masks = [], []
    for i in source.split_indices("train"):
        for _ in range(yaws_per_panorama):
            _, d, m = render_sample(
                source, int(i), xi, yaw_deg=float(rng.uniform(0, 360)), size=size, render_size=render_size
            )
            depths.append(d)
            masks.append(m)
    depth = np.stack(depths)
    mask = np.stack(masks)
    constant = best_constant(depth, mask, "delta1")
    constant_absrel = best_constant(depth, mask, "abs_rel")
    count = mask.sum(axis=0)
    per_pixel = np.where(count > 0, (depth * mask).sum(axis=0) / np.maximum(count, 1), constant).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels never valid (outside the circle)
        per_pixel_median = np.nanmedian(np.where(mask, depth, np.nan), axis=0)
    per_pixel_median = np.where(np.isfinite(per_pixel_median), per_pixel_median, constant).astype(np.float32)
    test = test_set(source, xi, size=size, render_size=render_size, cache=cache)
    t_depth, t_mask = test["depth"], test["mask"]
    out = {
        **({"lens": which["lens"]} if "lens" in which else {"xi": float(xi)}),
        "train_renders": int(len(depth)),
        "test_images": int(len(t_depth)),
        "constant_m": constant,
        "constant": score(np.float32(constant), t_depth, t_mask),
        "constant_absrel_m": constant_absrel,
        "constant_absrel": score(np.float32(constant_absrel), t_depth, t_mask),
        "per_pixel_mean": score(per_pixel, t_depth, t_mask),
        "per_pixel_median": score(per_pixel_median, t_depth, t_mask),
        "per_image_median": score(per_image_median(t_depth, t_mask), t_depth, t_mask),
        "valid_fraction_test": float(t_mask.mean()),
        "test_depth_median_m": float(np.median(t_depth[t_mask])),
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(out, indent=1) + "\n")
    return out
