"""The image-blind floor: what a depth predictor that ignores the image scores on a fixed-ξ test set.

Two predictors, fitted on the training panoramas rendered at the test ξ (several random yaws each): the best constant
depth (the constant that maximises δ1 on the training renders, found on a log grid) and the per-pixel mean depth over
the valid training pixels. Both are scored on the test set with per-image δ1 and AbsRel averaged over images. A
trained network must clear these figures to show it reads the image.

The metrics here are a small local copy (the official ones live in darswin_jax.train): per image over the valid
pixels, AbsRel = mean |p − t| / t and δ1 = the fraction with max(p/t, t/p) < 1.25, then averaged over images.
"""

from __future__ import annotations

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
    """Fit the two image-blind predictors on the training split, score them on the ξ test set (see module doc)."""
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
    # Best constant: maximise the mean per-image δ1 on the training renders over a fine log grid.
    grid = np.exp(np.linspace(np.log(0.3), np.log(8.0), 200))
    scores = [depth_metrics(np.full(depth.shape, c, np.float32), depth, mask)["d1"] for c in grid[::4]]
    coarse = grid[::4][int(np.argmax(scores))]
    fine = coarse * np.exp(np.linspace(-0.05, 0.05, 21))
    scores = [depth_metrics(np.full(depth.shape, c, np.float32), depth, mask)["d1"] for c in fine]
    constant = float(fine[int(np.argmax(scores))])
    count = mask.sum(axis=0)
    per_pixel = np.where(count > 0, (depth * mask).sum(axis=0) / np.maximum(count, 1), constant).astype(
        np.float32
    )
    test = test_set(source, xi, size=size, render_size=render_size, cache=cache)
    t_depth, t_mask = test["depth"], test["mask"]
    return {
        "xi": float(xi),
        "train_renders": int(len(depth)),
        "test_images": int(len(t_depth)),
        "constant_m": constant,
        "constant": depth_metrics(np.full(t_depth.shape, constant, np.float32), t_depth, t_mask),
        "per_pixel_mean": depth_metrics(np.broadcast_to(per_pixel, t_depth.shape), t_depth, t_mask),
        "valid_fraction_test": float(t_mask.mean()),
        "test_depth_median_m": float(np.median(t_depth[t_mask])),
    }
