"""Fixed-ξ and fixed-lens test sets: contents equal the plain warp at yaw 0, cached on disk and identical on reload."""

import numpy as np
import pytest

from darswin_jax import lens, lens_text
from darswin_jax.data import RGB_MEAN, RGB_STD, ProceduralSource, fisheye_from_panorama
from darswin_jax.data import test_set as build_test_set
from darswin_jax.data import test_sets as build_test_sets

OPTS = dict(size=16, render_size=32)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return ProceduralSource(14, height=16, cache=tmp_path_factory.mktemp("cache"), progress=False)


# TUM VI cam0 (docs/results/lens_zero_shot): a real calibration, monotone far past 175°.
TUM_VI = "kb:0.0034823894022493434,0.0007150348452162257,-0.0020532361418706202,0.00020293673591811182"


def test_contents_and_cache(source, tmp_path):
    ts = build_test_set(source, 0.45, cache=tmp_path, **OPTS)
    idx = source.split_indices("test")
    np.testing.assert_array_equal(ts["index"], idx)
    assert set(ts) == {"image", "depth", "mask", "xi", "index"}
    assert ts["image"].shape == (len(idx), 16, 16, 3) and np.all(ts["xi"] == np.float32(0.45))
    for j, i in enumerate(idx):
        rgb, depth, mask = fisheye_from_panorama(*source.load(int(i)), float(np.float32(0.45)), **OPTS)
        np.testing.assert_allclose(ts["image"][j], (rgb - RGB_MEAN) / RGB_STD, atol=1e-6)
        np.testing.assert_array_equal(ts["depth"][j], depth)
        np.testing.assert_array_equal(ts["mask"][j], mask)
    files = list((tmp_path / "testsets").iterdir())
    assert len(files) == 1
    files[0].write_bytes(files[0].read_bytes())  # reload path: same bytes, same arrays
    again = build_test_set(source, 0.45, cache=tmp_path, **OPTS)
    for k in ts:
        np.testing.assert_array_equal(again[k], ts[k])
    # the cache key includes the settings: another size is a new file
    build_test_set(source, 0.45, cache=tmp_path, size=8, render_size=32)
    assert len(list((tmp_path / "testsets").iterdir())) == 2


def test_all_sets(source, tmp_path):
    sets = build_test_sets(source, (0.0, 0.5, 1.0), cache=tmp_path, progress=False, **OPTS)
    assert sorted(sets) == [0.0, 0.5, 1.0]
    assert not np.array_equal(sets[0.0]["image"], sets[1.0]["image"])
    with pytest.raises(ValueError, match="xi"):
        build_test_set(source, -0.2, cache=tmp_path, **OPTS)


def test_lens_test_set_contents_and_cache(tmp_path):
    source = ProceduralSource(10, height=16, cache=tmp_path, progress=False)
    opts = dict(size=16, render_size=32, cache=tmp_path)
    kb = lens_text.lens_from_spec(TUM_VI)
    ts = build_test_set(source, kb, **opts)
    assert set(ts) == {"image", "depth", "mask", "index", "lens_k1", "lens_k2", "lens_k3", "lens_k4"}
    assert np.all(ts["lens_k1"] == np.float32(kb.k1))
    i = int(source.split_indices("test")[0])
    _, depth, mask = fisheye_from_panorama(*source.load(i), kb, size=16, render_size=32)
    np.testing.assert_array_equal(ts["depth"][0], depth)
    np.testing.assert_array_equal(ts["mask"][0], mask)
    eq = build_test_set(source, lens.Equidistant(), **opts)
    assert "xi" not in eq and not any(k.startswith("lens_") for k in eq)
    # a unified lens is its ξ set: the same arrays and the same cache file
    uni = build_test_set(source, lens.UnifiedLens(0.6), **opts)
    xi = build_test_set(source, 0.6, **opts)
    for k in xi:
        np.testing.assert_array_equal(uni[k], xi[k])
    names = sorted(p.name.split("_")[0] + "_" + p.name.split("_")[1] for p in (tmp_path / "testsets").iterdir())
    assert len(names) == 3 and sum(n.startswith("lens_kb") for n in names) == 1
    with pytest.raises(ValueError, match="folds at"):
        build_test_set(source, lens.KannalaBrandt(-0.3, 0.0, 0.0, 0.0), **opts)
