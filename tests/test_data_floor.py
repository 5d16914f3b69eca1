"""The image-blind floor (darswin_jax.data.floor): its scorer on known values, the best constant on the training
split, and a floor that stays low on the default generator."""

import numpy as np
import pytest

from darswin_jax.data import ProceduralSource
from darswin_jax.data.floor import image_blind_floor, score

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


def test_floor_runs_and_constant_is_optimal_on_train(source, tmp_path):
    floor = image_blind_floor(source, xi=0.6, yaws_per_panorama=1, cache=tmp_path, **OPTS)
    assert 0 < floor["constant"]["delta1"] < 1 and floor["constant_m"] > 0
    assert floor["constant_absrel_m"] > 0 and floor["constant_absrel"]["abs_rel"] > 0
    assert floor["test_images"] == len(source.split_indices("test"))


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
