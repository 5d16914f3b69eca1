"""ξ bands and lens families: the paper's ranges, custom ranges, the draws, a family's parameter box and its fold
check, and every bad input."""

import re

import numpy as np
import pytest

from darswin_jax import lens
from darswin_jax.data import (
    TEST_XIS,
    XI_BANDS,
    LensFamily,
    draw_xi,
    resolve_xi_range,
)

KB = "kb:-0.02..0.02,0.0..0.005,0.0,0.0"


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


def test_lens_family_from_spec():
    fam = LensFamily.from_spec(" kb:-0.02..0.02, 0..0.005,0,0")
    assert fam == LensFamily("kb", ((-0.02, 0.02), (0.0, 0.005), (0.0, 0.0), (0.0, 0.0)))
    assert LensFamily.from_spec(fam.spec()) == fam and fam.spec() == KB
    assert len(fam.corners()) == 4 and fam.centre() == lens.KannalaBrandt(0.0, float(np.float32(0.0025)), 0.0, 0.0)
    assert LensFamily.from_spec("equisolid").draw(np.random.default_rng(0)) == lens.Equisolid()
    draws = [fam.draw(np.random.default_rng(s)) for s in range(50)]
    assert draws[3] == fam.draw(np.random.default_rng(3))  # a pure function of the generator
    k1 = np.array([d.k1 for d in draws])
    assert np.all((k1 >= -0.02) & (k1 <= 0.02)) and np.all(k1 == k1.astype(np.float32)) and k1.std() > 0.005
    assert all(d.k3 == 0.0 and d.k4 == 0.0 for d in draws)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("kb:0.1..0,0,0,0", "needs LO <= HI"),
        ("kb:0..0.1,0", "kb takes 4 comma-separated number(s), got 2"),
        ("kb:0..x,0,0,0", "parameters must be numbers"),
        ("unified:-0.1..0.5", "xi must be >= 0"),
        ("unified-poly:-0.1..2.5,0,0", "xi must be >= 0"),
        ("fisheye", "unknown lens 'fisheye'"),
    ],
)
def test_lens_family_errors(spec, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        LensFamily.from_spec(spec)


def test_lens_family_check_names_the_fold_of_a_corner():
    LensFamily.from_spec(KB).check(175.0)
    with pytest.raises(ValueError, match=r"KannalaBrandt\(k1=-0.3.* folds at theta = 60.39"):
        LensFamily.from_spec("kb:-0.3..0,0,0,0").check(175.0)


def test_lens_mixture_text_round_trip_and_draws():
    from darswin_jax.data import LensMixture, lens_distribution

    spec = "mix:0.75*unified:0.0..3.0|0.25*equisolid"
    mix = LensMixture.from_spec(spec)
    assert mix.spec() == spec and LensMixture.from_spec(mix.spec()) == mix
    assert lens_distribution(spec) == mix and lens_distribution("equisolid") == LensFamily.from_spec("equisolid")
    rng = np.random.default_rng(0)
    draws = [mix.draw(rng) for _ in range(4000)]
    share = np.mean([isinstance(d, lens.Equisolid) for d in draws])
    assert abs(share - 0.25) < 0.03  # 4000 draws: the binomial sd is 0.007
    xis = np.array([d.xi for d in draws if isinstance(d, lens.UnifiedLens)])
    assert xis.min() >= 0 and xis.max() <= 3 and abs(xis.mean() - 1.5) < 0.06


@pytest.mark.parametrize(
    "spec, match",
    [
        ("unified:0..3|equisolid", "must start with 'mix:'"),
        ("mix:", "no empty part"),
        ("mix:0.5*equisolid|", "no empty part"),
        ("mix:equisolid", "needs a weight"),
        ("mix:0*equisolid", "weights must be > 0"),
        ("mix:x*equisolid", "parameters must be numbers"),
        ("mix:1*fisheye", "unknown lens"),
    ],
)
def test_lens_mixture_bad_text(spec, match):
    from darswin_jax.data import LensMixture

    with pytest.raises(ValueError, match=match):
        LensMixture.from_spec(spec)


def test_lens_mixture_check_names_a_folding_component():
    from darswin_jax.data import LensMixture

    with pytest.raises(ValueError, match="folds at"):
        LensMixture.from_spec("mix:1*equisolid|1*kb:-0.3..0,0,0,0").check()
