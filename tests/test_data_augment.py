"""Augmentation: identical transforms of image, depth and mask; the FOV circle maps onto itself; a rotation
about the optical axis is an exact roll of the polar grid."""

import numpy as np
import pytest

from darswin_jax.data import augment_sample, fisheye_rays, roll_polar, rotate_sample
from darswin_jax.sampling import sample_polar


def _sample(size=32, seed=0):
    rng = np.random.default_rng(seed)
    _, inside = fisheye_rays(0.5, size=size)
    rgb = rng.random((size, size, 3)).astype(np.float32) * inside[..., None]
    depth = (rng.uniform(0.5, 7.9, (size, size)) * inside).astype(np.float32)
    return rgb, depth, inside


DIHEDRAL = [(k, f) for k in range(4) for f in (None, 0, 1)]


def _dihedral(x, k, f):
    y = np.rot90(x, k, axes=(0, 1))
    return y if f is None else np.flip(y, axis=f)


def test_same_transform_on_image_depth_and_mask():
    """rot90 + flip (and identity) are found exactly in the depth, and the image got the same map; the other
    draws (small rotations) take depth values by nearest copy; the mask is always recomputed from the
    depth."""
    rgb, depth, inside = _sample()
    n_grid = 0
    for seed in range(40):
        a_rgb, a_depth, a_mask = augment_sample(np.random.default_rng(seed), rgb, depth, mode="published")
        np.testing.assert_array_equal(a_mask, (a_depth > 0) & (a_depth <= 8))
        maps = [(k, f) for k, f in DIHEDRAL if np.array_equal(_dihedral(depth, k, f), a_depth)]
        if maps:
            n_grid += 1
            assert any(np.array_equal(_dihedral(rgb, k, f), a_rgb) for k, f in maps)
        else:
            assert np.isin(a_depth[a_depth > 0], depth).all()
    assert 20 <= n_grid < 40  # about 3/4 of the draws are exact grid maps


def test_circle_maps_onto_itself():
    """Grid maps keep the FOV circle exactly; a small rotation resamples a ~1-px rim outside it, which
    `inside` clears."""
    rgb, depth, inside = _sample()
    moved = 0
    for seed in range(30):
        _, a_depth, _ = augment_sample(np.random.default_rng(seed), rgb, depth, mode="published")
        moved += np.any(a_depth[~inside] > 0)
        a_rgb, a_depth, _ = augment_sample(np.random.default_rng(seed), rgb, depth, mode="published", inside=inside)
        assert np.all(a_depth[~inside] == 0) and np.all(a_rgb[~inside] == 0)
    assert 0 < moved < 15


def test_rotation_resamples_about_the_centre():
    rgb, depth, _ = _sample()
    r90, d90 = rotate_sample(rgb, depth, 90.0)
    np.testing.assert_allclose(r90, np.rot90(rgb, 1, axes=(0, 1)), atol=1e-5)
    np.testing.assert_array_equal(d90, np.rot90(depth, 1))


def test_flip_mode_and_none():
    rgb, depth, _ = _sample()
    outs = [augment_sample(np.random.default_rng(s), rgb, depth, mode="flip")[1] for s in range(10)]
    assert all(np.array_equal(o, depth) or np.array_equal(o, depth[:, ::-1]) for o in outs)
    assert any(np.array_equal(o, depth[:, ::-1]) for o in outs)
    n = augment_sample(np.random.default_rng(0), rgb, depth, mode="none")
    np.testing.assert_array_equal(n[1], depth)
    with pytest.raises(ValueError, match="augmentation"):
        augment_sample(np.random.default_rng(0), rgb, depth, mode="mixup")


def test_optical_axis_rotation_is_a_polar_roll():
    rgb, _, _ = _sample(64)
    polar = np.asarray(sample_polar(rgb, 0.5))
    for k in (1, 2, 3):
        turned = np.ascontiguousarray(np.rot90(rgb, k, axes=(0, 1)))
        np.testing.assert_allclose(np.asarray(sample_polar(turned, 0.5)), roll_polar(polar, 64 * k), atol=1e-5)


def test_flip_crescent_blacks_out_what_a_tilted_camera_does_not_see():
    """flip-crescent: the flip, then for about half the samples the crescent of a random tilt's level view, black
    and out of the mask; the draws before it are flip's, so a flip run's samples are unchanged."""
    from darswin_jax import level
    from darswin_jax.level import crescent_mask

    rgb, depth, inside = _sample(size=64)
    t = (2 * np.arange(64) + 1) / 64 - 1
    circle = np.hypot(t[:, None], t[None, :]) <= 1
    # the mask is level_maps' invalid pixels within the circle; a roll alone leaves none, a pitch a crescent
    assert not crescent_mask(0.5, 0.0, 10.0).any()
    cut = crescent_mask(0.5, 15.0, 0.0)
    np.testing.assert_array_equal(cut, ~level.level_maps(0.5, 15.0, 0.0, size=64)[2] & circle)
    # looking up, the tilted camera misses the bottom of the level view (image rows grow downwards)
    assert 0.05 < cut[circle].mean() < 0.3 and cut[32:].sum() > 10 * cut[:32].sum()
    cut_any = 0
    for seed in range(20):
        flip = augment_sample(np.random.default_rng(seed), rgb, depth, mode="flip")
        got = augment_sample(np.random.default_rng(seed), rgb, depth, mode="flip-crescent", curve=0.5)
        seen = got[2] | ~flip[2]  # where the flip's sample is valid and the crescent's is not: the crescent
        hole = flip[2] & ~got[2]
        np.testing.assert_array_equal(got[0][~hole], flip[0][~hole])
        assert np.all(got[0][hole] == 0) and np.all(got[1][hole] == 0) and seen.any()
        cut_any += bool(hole.any())
    assert 5 <= cut_any <= 15  # about half the samples
    with pytest.raises(ValueError, match="needs the image's lens"):
        augment_sample(np.random.default_rng(0), rgb, depth, mode="flip-crescent")


def test_flip_noise_adds_gaussian_noise_inside_the_circle_only():
    """flip-noise: the flip's sample (same draws first), plus N(0, σ²) per pixel and channel inside the circle,
    σ uniform in [0, NOISE_MAX], clipped to [0, 1]; depth and mask untouched."""
    from darswin_jax.data.augment import NOISE_MAX

    size = 128
    _, inside = fisheye_rays(0.5, size=size)
    rgb = np.full((size, size, 3), 0.5, np.float32) * inside[..., None]  # mid-grey: no clipping
    depth = (np.full((size, size), 3.0) * inside).astype(np.float32)
    sigmas = []
    for seed in range(12):
        flip = augment_sample(np.random.default_rng(seed), rgb, depth, mode="flip", inside=inside)
        got = augment_sample(np.random.default_rng(seed), rgb, depth, mode="flip-noise", inside=inside)
        np.testing.assert_array_equal(got[1], flip[1])
        np.testing.assert_array_equal(got[2], flip[2])
        noise = got[0] - flip[0]
        assert np.all(noise[~inside] == 0) and got[0].min() >= 0 and got[0].max() <= 1
        rng_sigma = np.random.default_rng(seed)
        rng_sigma.random()  # the flip's draw
        sigma = rng_sigma.uniform(0.0, NOISE_MAX)
        np.testing.assert_allclose(noise[inside].std(), sigma, rtol=0.03, atol=2e-4)
        assert abs(noise[inside].mean()) < 3 * sigma / np.sqrt(noise[inside].size) + 1e-6
        sigmas.append(noise[inside].std())
    assert min(sigmas) < 0.3 * NOISE_MAX and max(sigmas) > 0.7 * NOISE_MAX
