"""The image-blind floor: what a depth predictor that ignores the image scores on a fixed-ξ test set.

The predictors are fitted on the training panoramas rendered at the test ξ (several random yaws each): the
best constant depth (the constant that maximises δ1 on the training renders, on a log grid; also the one that
minimises AbsRel), the per-pixel mean depth over the valid training pixels, and the per-pixel median (a
stronger blind baseline). All are scored on the test set with per-image δ1 and AbsRel averaged over images. A
trained network must clear these figures to show that it reads the image.

The metrics here are a small local copy (the official ones live in darswin_jax.train): per image over the
valid pixels, AbsRel = mean |p − t| / t and δ1 = the fraction with max(p/t, t/p) < 1.25, then averaged over
images.
"""

from __future__ import annotations

import warnings

import numpy as np

from darswin_jax.data.loader import render_sample
from darswin_jax.data.testsets import test_set

__all__ = ["depth_metrics", "image_blind_floor"]


def depth_metrics(pred: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """δ1 and AbsRel per image over `mask`, averaged over images with at least one valid pixel.

    pred, target (N, H, W) metres (pred > 0), mask (N, H, W) bool.
    """
    pred = np.broadcast_to(pred, target.shape)
    d1, absrel = [], []
    for p, t, m in zip(pred, target, mask, strict=True):
        if not m.any():
            continue
        p, t = p[m].astype(np.float64), t[m].astype(np.float64)
        d1.append(np.mean(np.maximum(p / t, t / p) < 1.25))
        absrel.append(np.mean(np.abs(p - t) / t))
    if not d1:
        raise ValueError("no image has a valid pixel")
    return {"d1": float(np.mean(d1)), "abs_rel": float(np.mean(absrel)), "images": len(d1)}


def _best_constant(depth: np.ndarray, mask: np.ndarray, metric: str) -> float:
    """The constant depth that is best for `metric` ("d1": highest, "abs_rel": lowest) on (depth, mask): a log
    grid over [0.3, 8] m, then a finer one around the winner."""
    sign = -1.0 if metric == "d1" else 1.0

    def score(c: float) -> float:
        return sign * depth_metrics(np.full(depth.shape, c, np.float32), depth, mask)[metric]

    coarse = np.exp(np.linspace(np.log(0.3), np.log(8.0), 50))
    best = coarse[int(np.argmin([score(c) for c in coarse]))]
    fine = best * np.exp(np.linspace(-0.08, 0.08, 33))
    return float(fine[int(np.argmin([score(c) for c in fine]))])


def image_blind_floor(
    source,
    *,
    xi: float = 0.6,
    yaws_per_panorama: int = 4,
    seed: int = 0,
    size: int = 64,
    render_size: int = 512,
    cache=None,
) -> dict[str, object]:
    """Fit the image-blind predictors on the training split and score them on the ξ test set (module doc)."""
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
    constant = _best_constant(depth, mask, "d1")
    constant_absrel = _best_constant(depth, mask, "abs_rel")
    count = mask.sum(axis=0)
    per_pixel = np.where(count > 0, (depth * mask).sum(axis=0) / np.maximum(count, 1), constant).astype(
        np.float32
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels never valid (outside the circle)
        per_pixel_median = np.nanmedian(np.where(mask, depth, np.nan), axis=0)
    per_pixel_median = np.where(np.isfinite(per_pixel_median), per_pixel_median, constant).astype(np.float32)
    test = test_set(source, xi, size=size, render_size=render_size, cache=cache)
    t_depth, t_mask = test["depth"], test["mask"]
    return {
        "xi": float(xi),
        "train_renders": int(len(depth)),
        "test_images": int(len(t_depth)),
        "constant_m": constant,
        "constant": depth_metrics(np.full(t_depth.shape, constant, np.float32), t_depth, t_mask),
        "constant_absrel_m": constant_absrel,
        "constant_absrel": depth_metrics(
            np.full(t_depth.shape, constant_absrel, np.float32), t_depth, t_mask
        ),
        "per_pixel_mean": depth_metrics(np.broadcast_to(per_pixel, t_depth.shape), t_depth, t_mask),
        "per_pixel_median": depth_metrics(np.broadcast_to(per_pixel_median, t_depth.shape), t_depth, t_mask),
        "valid_fraction_test": float(t_mask.mean()),
        "test_depth_median_m": float(np.median(t_depth[t_mask])),
    }
