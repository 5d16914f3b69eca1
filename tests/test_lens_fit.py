"""lens_fit: the equivalent unified ξ of a lens and the pixel error between two lenses, against closed forms and a
brute-force search written here."""

import math

import numpy as np
import pytest

from darswin_jax import lens, lens_fit

FOV = 175.0


def _rho_unified(theta, xi):
    """The unified lens' radius normalised at the 175° rim, written out: sin θ / (cos θ + ξ) over its rim value."""
    rim = math.radians(FOV) / 2
    return (np.sin(theta) / (np.cos(theta) + xi)) / (math.sin(rim) / (math.cos(rim) + xi))


def _theta():
    return math.radians(FOV) / 2 * np.arange(1, lens_fit.FIT_ANGLES + 1) / lens_fit.FIT_ANGLES


@pytest.mark.parametrize("xi", [0.0, 0.05, 0.3, 0.6, 1.0, 1.7, 2.2, 3.0])
def test_a_unified_lens_is_its_own_equivalent(xi):
    assert float(lens_fit.equivalent_xi(lens.UnifiedLens(xi), FOV)) == pytest.approx(xi, abs=1e-6)


def test_the_stereographic_lens_is_unified_xi_one():
    # tan(θ/2) = sin θ / (cos θ + 1): the same curve, so the fit is exact.
    assert float(lens_fit.equivalent_xi(lens.Stereographic(), FOV)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    "curve",
    [lens.Equidistant(), lens.Equisolid(), lens.KannalaBrandt(-0.013721808, 0.020727426, -0.012786477, 0.002524227)],
    ids=["equidistant", "equisolid", "kb-uzh"],
)
def test_the_fit_matches_a_brute_force_search(curve):
    theta = _theta()
    r = np.array([float(curve.radius_np(np.float64(t))) for t in theta])
    target = r / r[-1]
    grid = np.arange(0.0, 6.0, 1e-4)
    sse = [np.sum((_rho_unified(theta, x) - target) ** 2) for x in grid]
    brute = grid[int(np.argmin(sse))]
    fit = float(lens_fit.equivalent_xi(curve, FOV))
    assert fit == pytest.approx(brute, abs=2e-4)
    assert np.sum((_rho_unified(theta, fit) - target) ** 2) <= min(sse) + 1e-12


def test_a_batch_of_lenses_gives_one_xi_each():
    curves = [lens.UnifiedLens(0.2), lens.Equidistant(), lens.UnifiedLens(2.5)]
    out = lens_fit.equivalent_xi(curves, FOV)
    assert out.shape == (3,)
    assert out[0] == pytest.approx(0.2, abs=1e-6) and out[2] == pytest.approx(2.5, abs=1e-6)
    assert out[1] == pytest.approx(float(lens_fit.equivalent_xi(lens.Equidistant(), FOV)), abs=1e-9)


def test_radius_error_in_pixels_against_the_formula():
    theta = _theta()
    want = np.abs(_rho_unified(theta, 0.5) - _rho_unified(theta, 0.6)) * 64 / 2
    mean, worst = lens_fit.radius_error_px(lens.UnifiedLens(0.5), lens.UnifiedLens(0.6), fov_deg=FOV, size=64)
    assert mean == pytest.approx(want.mean(), rel=1e-9) and worst == pytest.approx(want.max(), rel=1e-9)
    assert lens_fit.radius_error_px(lens.Equidistant(), lens.Equidistant()) == (0.0, 0.0)


def test_unified_normalised_is_batched():
    out = lens_fit.unified_normalised(np.array([[0.1, 0.5], [1.0, 2.0]]), FOV)
    assert out.shape == (2, 2, lens_fit.FIT_ANGLES)
    np.testing.assert_allclose(out[1, 1], _rho_unified(_theta(), 2.0), rtol=1e-12)
    np.testing.assert_allclose(out[..., -1], 1.0)


def test_a_lens_that_folds_inside_the_fov_is_refused():
    with pytest.raises(ValueError, match="not monotone"):
        lens_fit.equivalent_xi(lens.KannalaBrandt(-0.3, 0.0, 0.0, 0.0), FOV)
