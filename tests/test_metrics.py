"""Depth metrics (darswin_jax.metrics) against the authors' PyTorch values (tests/golden/loss_metrics.npz), and the
median-scaled ones against numpy brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax.metrics import (
    MEDIAN_METRIC_NAMES,
    METRIC_NAMES,
    depth_metrics,
    evaluation_metrics,
    masked_median,
    mean_metrics,
)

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


# --- median scaling (the scale-aware scores): against numpy written independently of darswin_jax.metrics -------------


def _brute_force_metrics(p: np.ndarray, t: np.ndarray) -> dict[str, float]:
    """The metric formulas (docs/reference.md#evaluation) in float64 over one image's valid pixels p, t (1-D)."""
    p, t = p.astype(np.float64), t.astype(np.float64)
    ratio = np.maximum(p / t, t / p)
    d = np.log(p) - np.log(t)
    return {
        "abs_rel": np.mean(np.abs(p - t) / t),
        "sq_rel": np.mean((p - t) ** 2 / t),
        "rmse": np.sqrt(np.mean((p - t) ** 2)),
        "rmse_log": np.sqrt(np.mean(d**2)),
        "delta1": np.mean(ratio < 1.25),
        "delta2": np.mean(ratio < 1.25**2),
        "delta3": np.mean(ratio < 1.25**3),
        "log10": np.mean(np.abs(np.log10(p) - np.log10(t))),
        "silog": np.sqrt(np.mean(d**2) - 0.85 * np.mean(d) ** 2),
    }


def _random_set(seed=0):
    """5 images of 6 x 7: valid counts odd, even, one pixel, all, none (a target <= 0 is invalid too)."""
    rng = np.random.default_rng(seed)
    target = rng.uniform(0.5, 8.0, (5, 6, 7)).astype(np.float32)
    pred = (target * rng.lognormal(0.3, 0.3, target.shape)).astype(np.float32)
    mask = rng.random(target.shape) < 0.5
    mask[0].flat[:] = False
    mask[0].flat[:13] = True  # 13 valid: odd
    mask[1].flat[:] = False
    mask[1].flat[5:25] = True  # 20 valid: even
    mask[1].flat[6] = True
    target[1].flat[6] = 0.0  # masked in but target 0: invalid (still 20, but 21 in the mask)
    mask[1].flat[25] = True  # 21 in the mask
    mask[2] = False
    mask[2, 3, 4] = True  # a single valid pixel
    mask[3] = True
    mask[4] = False  # none
    return pred, target, mask


def test_masked_median_is_numpys_median_for_odd_and_even_counts():
    x = jnp.array([[[3.0, 1.0, 10.0, 2.0]], [[3.0, 1.0, 10.0, 2.0]], [[5.0, 7.0, 1.0, 9.0]]])
    valid = jnp.array([[[True, True, True, True]], [[True, True, False, True]], [[False] * 4]])
    med = np.asarray(jax.jit(masked_median)(x, valid))
    assert med[0] == np.median([3.0, 1.0, 10.0, 2.0]) == 2.5  # even count: the mean of the two middle values
    assert med[1] == np.median([3.0, 1.0, 2.0]) == 2.0
    assert np.isnan(med[2])
    pred, target, mask = _random_set()
    valid = mask & (target > 0)
    got = np.asarray(masked_median(jnp.asarray(target), jnp.asarray(valid)))
    want = [np.median(target[i][valid[i]]) if valid[i].any() else np.nan for i in range(len(target))]
    np.testing.assert_array_equal(got, np.asarray(want, np.float32))


def test_median_scaled_metrics_match_numpy_brute_force():
    pred, target, mask = _random_set()
    m = evaluation_metrics(pred, target, mask)
    scaled = depth_metrics(pred, target, mask, scale="median")
    plain = depth_metrics(pred, target, mask)
    for i in range(len(pred)):
        v = mask[i] & (target[i] > 0)
        assert int(m["n_valid"][i]) == v.sum()
        if not v.any():
            assert np.isnan(float(m["median_scale"][i]))
            for name in METRIC_NAMES:
                assert np.isnan(float(m[name + "_med"][i])) and np.isnan(float(scaled[name][i]))
            continue
        p, t = pred[i][v].astype(np.float64), target[i][v].astype(np.float64)
        s = np.median(t) / np.median(p)
        assert float(m["median_scale"][i]) == pytest.approx(s, rel=1e-6)
        want, want_plain = _brute_force_metrics(p * s, t), _brute_force_metrics(p, t)
        for name in METRIC_NAMES:
            assert float(m[name + "_med"][i]) == pytest.approx(want[name], rel=2e-5, abs=1e-6), (i, name)
            # compiled (the scaled scores of evaluation_metrics) and eager (depth_metrics) agree to float32 rounding
            assert float(scaled[name][i]) == pytest.approx(float(m[name + "_med"][i]), rel=1e-6, abs=1e-6), (i, name)
            # the metric keys of evaluation_metrics are depth_metrics' own, to the bit (the published CSVs' digits)
            assert float(m[name][i]) == float(plain[name][i]), (i, name)
            assert float(m[name][i]) == pytest.approx(want_plain[name], rel=2e-5, abs=1e-6), (i, name)
    # the single-pixel image is exact after scaling
    assert float(m["abs_rel_med"][2]) == pytest.approx(0.0, abs=1e-7) and float(m["delta1_med"][2]) == 1.0
    means = mean_metrics(m)
    assert means["n_images"] == 4
    assert set(MEDIAN_METRIC_NAMES) <= set(means) and set(METRIC_NAMES) <= set(means)
    np.testing.assert_allclose(means["delta1_med"], np.nanmean(np.asarray(m["delta1_med"], np.float64)), rtol=1e-12)


@pytest.mark.parametrize("c", [0.1, 3.7, 250.0])
def test_median_scaled_metrics_are_scale_invariant(c):
    pred, target, mask = _random_set(1)
    base = depth_metrics(pred, target, mask, scale="median")
    moved = depth_metrics(pred * np.float32(c), target, mask, scale="median")
    for name in METRIC_NAMES:
        np.testing.assert_allclose(np.asarray(moved[name]), np.asarray(base[name]), rtol=2e-5, atol=1e-6, err_msg=name)
    # a prediction that is the target at another scale: perfect after median scaling, not before
    exact = depth_metrics(target * np.float32(c), target, mask, scale="median")
    has = np.asarray(exact["n_valid"]) > 0
    np.testing.assert_array_equal(np.asarray(exact["delta1"])[has], 1.0)
    np.testing.assert_allclose(np.asarray(exact["abs_rel"])[has], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(exact["median_scale"])[has], 1 / c, rtol=1e-6)
    assert np.all(np.asarray(depth_metrics(target * np.float32(c), target, mask)["delta1"])[has] == 0.0)


def test_median_scaling_on_the_golden_images_and_bad_scale(lm):
    m = evaluation_metrics(lm["pred"], lm["target"], lm["mask"])
    for j, name in enumerate(lm["metric_names"].tolist()):  # the metric scores stay the published ones
        np.testing.assert_allclose(np.asarray(m[GOLDEN_NAMES.get(name, name)]), lm["metrics_per_image"][:, j],
                                   rtol=2e-6, atol=1e-7)  # fmt: skip
    for i in range(len(lm["pred"])):
        v = lm["mask"][i].astype(bool) & (lm["target"][i] > 0)
        p, t = np.maximum(lm["pred"][i][v].astype(np.float64), 1e-24), lm["target"][i][v].astype(np.float64)
        want = _brute_force_metrics(p * np.median(t) / np.median(p), t)
        for name in ("abs_rel", "delta1", "rmse_log"):
            assert float(m[name + "_med"][i]) == pytest.approx(want[name], rel=2e-5, abs=1e-6), (i, name)
    with pytest.raises(ValueError, match="scale must be 'none' or 'median'"):
        depth_metrics(lm["pred"], lm["target"], lm["mask"], scale="mean")
