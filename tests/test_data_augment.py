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
