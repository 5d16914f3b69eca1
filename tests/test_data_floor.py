"""The image-blind floor (darswin_jax.data.floor): its scorer on known values, the best constant on the training
split, the scale-aware per-image median constant against brute force, and a floor that stays low on the default
generator."""

import numpy as np
import pytest

from darswin_jax.data import ProceduralSource, testsets
from darswin_jax.data.floor import image_blind_floor, per_image_median, score

OPTS = dict(size=16, render_size=32)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return ProceduralSource(14, height=16, cache=tmp_path_factory.mktemp("cache"), progress=False)


def test_local_metrics_on_known_values():
    t = np.array([[[1.0, 2.0], [4.0, 8.0]]])
    p = np.array([[[1.2, 2.6], [4.0, 1.0]]])
    m = np.ones_like(t, dtype=bool)
    out = score(p, t, m)
    assert out["delta1"] == pytest.approx(0.5)  # 1.2 and 4.0 within 1.25; 2.6/2 = 1.3 and 8 are not
    assert out["abs_rel"] == pytest.approx(np.mean([0.2, 0.3, 0.0, 0.875]))
    with pytest.raises(ValueError, match="no image"):
        score(p, t, ~m)


def _brute_force(pred_of, depth, mask):
    """Mean over images with valid pixels of per-image δ1 and AbsRel, pred_of(i, t) the prediction of image i's valid
    target depths t (1-D), in float64."""
    d1, ar = [], []
    for i in range(len(depth)):
        v = mask[i] & (depth[i] > 0)
        if v.any():
            t = depth[i][v].astype(np.float64)
            p = pred_of(i, t)
            d1.append(np.mean(np.maximum(p / t, t / p) < 1.25))
            ar.append(np.mean(np.abs(p - t) / t))
    return np.mean(d1), np.mean(ar)


def test_per_image_median_floor_against_brute_force():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.4, 9.0, (4, 5, 6)).astype(np.float32)
    mask = rng.random(depth.shape) < 0.6
    mask[1] = False
    mask[1, :, :2] = True  # 10 valid pixels: an even count
    mask[3] = False  # no valid pixel: not scored
    pred = per_image_median(depth, mask)
    for i in range(3):
        assert np.all(pred[i] == np.float32(np.median(depth[i][mask[i]])))
    out = score(pred, depth, mask)
    d1, ar = _brute_force(lambda i, t: np.full_like(t, np.median(t)), depth, mask)
    assert out["n_images"] == 3
    assert out["delta1"] == pytest.approx(d1) and out["abs_rel"] == pytest.approx(ar, rel=1e-5)
    # median scaling leaves it as it is, and is what any constant becomes
    assert out["delta1_med"] == pytest.approx(out["delta1"]) and out["abs_rel_med"] == pytest.approx(out["abs_rel"])
    const = score(np.float32(2.5), depth, mask)
    assert const["delta1_med"] == pytest.approx(d1) and const["abs_rel_med"] == pytest.approx(ar, rel=1e-5)
    # a prediction that knows the layout but not the scale: perfect once median-scaled, the floor beaten
    shape = score(depth * 1.7, depth, mask)
    assert shape["delta1"] == 0.0 and shape["delta1_med"] == 1.0 and shape["abs_rel_med"] < 1e-6


@pytest.mark.slow
def test_floor_runs_and_constant_is_optimal_on_train(source, tmp_path):
    floor = image_blind_floor(source, xi=0.6, yaws_per_panorama=1, cache=tmp_path, **OPTS)
    assert 0 < floor["constant"]["delta1"] < 1 and floor["constant_m"] > 0
    assert floor["constant_absrel_m"] > 0 and floor["constant_absrel"]["abs_rel"] > 0
    assert floor["test_images"] == len(source.split_indices("test"))
    # the scale-aware floors: the per-image median constant, by brute force on the test set it was scored on
    test = testsets.test_set(source, 0.6, cache=tmp_path, **OPTS)
    d1, ar = _brute_force(lambda i, t: np.full_like(t, np.median(t)), test["depth"], test["mask"])
    assert floor["per_image_median"]["delta1"] == pytest.approx(d1)
    assert floor["per_image_median"]["abs_rel"] == pytest.approx(ar, rel=1e-5)
    assert floor["per_image_median"]["delta1_med"] == pytest.approx(d1)
    # every predictor also carries its median-scaled scores; the best constant's are the per-image median's
    for name in ("constant", "constant_absrel", "per_pixel_mean", "per_pixel_median"):
        assert 0 <= floor[name]["delta1_med"] <= 1 and floor[name]["abs_rel_med"] > 0, name
    assert floor["constant"]["delta1_med"] == pytest.approx(d1, abs=1e-3)


@pytest.mark.slow
def test_image_blind_floor_stays_low(tmp_path):
    """The scenes vary enough that no constant depth gets half of the pixels within 25 % (δ1 < 0.5), on a
    small sample of the default generator (60 panoramas, rendered at low resolution)."""
    from darswin_jax.data.floor import image_blind_floor

    src = ProceduralSource(60, height=32, cache=tmp_path, progress=False)
    floor = image_blind_floor(src, xi=0.6, yaws_per_panorama=1, size=32, render_size=64, cache=tmp_path)
    assert floor["test_images"] == 9
    assert floor["constant"]["delta1"] < 0.5
    assert floor["constant_absrel"]["abs_rel"] > 0.25
