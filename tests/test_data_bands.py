"""ξ bands: the paper's ranges, custom ranges, the draws, and every bad input."""

import numpy as np
import pytest

from darswin_jax.data import TEST_XIS, XI_BANDS, draw_xi, resolve_xi_range


def test_paper_bands():
    assert XI_BANDS == {
        "very-low": (0.0, 0.05),
        "low": (0.2, 0.35),
        "medium": (0.5, 0.7),
        "high": (0.85, 1.0),
    }
    assert resolve_xi_range("medium") == (0.5, 0.7)
    assert resolve_xi_range("Very_Low") == (0.0, 0.05)
    assert resolve_xi_range(xi_range=(0.1, 0.4)) == (0.1, 0.4)
    assert resolve_xi_range(xi_range=[0.3, 0.3]) == (0.3, 0.3)


def test_test_xis():
    assert len(TEST_XIS) == 21 and TEST_XIS[0] == 0.0 and TEST_XIS[-1] == 1.0
    np.testing.assert_allclose(np.diff(TEST_XIS), 0.05)


@pytest.mark.parametrize("band", list(XI_BANDS))
def test_draws_cover_the_band(band):
    lo, hi = XI_BANDS[band]
    x = draw_xi(np.random.default_rng(0), (lo, hi), size=4000)
    assert x.min() >= lo and x.max() <= hi
    # uniform: the extreme draws approach both ends and the mean is central
    assert x.min() < lo + 0.01 * (hi - lo) + 1e-12 and x.max() > hi - 0.01 * (hi - lo)
    assert abs(x.mean() - (lo + hi) / 2) < 0.02 * (hi - lo)


def test_fixed_range_draws_the_value():
    assert draw_xi(np.random.default_rng(0), (0.4, 0.4)) == 0.4
    np.testing.assert_array_equal(draw_xi(np.random.default_rng(0), (0.4, 0.4), size=3), [0.4] * 3)


@pytest.mark.parametrize(
    "band,xi_range,match",
    [
        (None, None, "give a"),
        ("low", (0.1, 0.2), "not both"),
        ("tiny", None, "unknown"),
        (None, (0.5, 0.2), "lo <= hi"),
        (None, (-0.1, 0.2), "lo <= hi"),
        (None, (0.2, 1.5), "lo <= hi"),
        (None, (0.1, float("nan")), "finite"),
        (None, (0.1,), "pair"),
        (None, "ab", "pair"),
    ],
)
def test_bad_ranges(band, xi_range, match):
    with pytest.raises(ValueError, match=match):
        resolve_xi_range(band, xi_range)
