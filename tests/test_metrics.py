"""Depth metrics (darswin_jax.metrics) against the authors' PyTorch values (tests/golden/loss_metrics.npz)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax.metrics import depth_metrics, mean_metrics

GOLDEN_NAMES = {"d1": "delta1", "d2": "delta2", "d3": "delta3"}


@pytest.mark.parametrize("layout", ["bhw", "bhw1"])
def test_depth_metrics_match_golden_per_image(lm, layout, as_layout):
    pred, target, mask = (as_layout(lm[k], layout) for k in ("pred", "target", "mask"))
    m = jax.jit(depth_metrics)(pred, target, mask)
    np.testing.assert_array_equal(np.asarray(m["n_valid"]), lm["n_valid"])
    for j, name in enumerate(lm["metric_names"].tolist()):
        key = GOLDEN_NAMES.get(name, name)
        assert m[key].shape == (4,)
        np.testing.assert_allclose(np.asarray(m[key]), lm["metrics_per_image"][:, j], rtol=2e-6, atol=1e-7)
    means = mean_metrics(m)
    for j, name in enumerate(lm["metric_names"].tolist()):
        np.testing.assert_allclose(means[GOLDEN_NAMES.get(name, name)], lm["metrics_mean"][j], rtol=2e-6)
    assert means["n_images"] == 4


def test_delta_thresholds_are_strict():
    target = jnp.ones((1, 1, 4))
    # ratios exactly 1.25 (not counted by δ1), just below, and 1.25² exactly, 1/1.25 just below.
    pred = jnp.array([[[1.25, 1.2499, 1.5625, 1 / 1.2499]]], jnp.float32)
    m = depth_metrics(pred, target, jnp.ones((1, 1, 4), bool))
    ratio = np.maximum(np.asarray(pred, np.float32), 1 / np.asarray(pred, np.float32))
    assert float(m["delta1"][0]) == pytest.approx(np.mean(ratio < np.float32(1.25)))
    assert float(m["delta1"][0]) == pytest.approx(0.5)


def test_metrics_skip_images_without_valid_pixels(lm):
    pred, target, mask = (lm[k].copy() for k in ("pred", "target", "mask"))
    mask[1] = False
    m = depth_metrics(pred, target, mask)
    assert int(m["n_valid"][1]) == 0 and np.isnan(float(m["abs_rel"][1]))
    means = mean_metrics(m)
    keep = [0, 2, 3]
    np.testing.assert_allclose(means["abs_rel"], lm["metrics_per_image"][keep, 3].mean(), rtol=2e-6)
    assert means["n_images"] == 3
