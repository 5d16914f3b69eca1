"""lens_text: a lens as a short text (the command lines' --lens SPEC) and back."""

import re

import pytest

from darswin_jax import lens, lens_text


@pytest.mark.parametrize(
    "spec, want",
    [
        ("equidistant", lens.Equidistant()),
        (" Equisolid ", lens.Equisolid()),
        ("stereographic", lens.Stereographic()),
        ("unified:0.6", lens.UnifiedLens(0.6)),
        ("kb:0.1, -0.02,0.003,-4e-4", lens.KannalaBrandt(0.1, -0.02, 0.003, -4e-4)),
        ("unified-poly:2.2134,0.0168,1.6549", lens.UnifiedPolynomial(2.2134, 0.0168, 1.6549)),
        ("theta-poly:-0.094,0.142,-0.0212", lens.ThetaPolynomial(-0.094, 0.142, -0.0212)),
    ],
)
def test_lens_from_spec(spec, want):
    got = lens_text.lens_from_spec(spec)
    assert got == want
    assert lens_text.lens_from_spec(lens_text.lens_spec(got)) == got  # the text form reads back to the same lens


@pytest.mark.parametrize(
    "spec, message",
    [
        ("fisheye", "unknown lens 'fisheye'"),
        ("equidistant:1", "equidistant takes no parameters"),
        ("unified", "unified takes 1 comma-separated number(s), got 0"),
        ("unified:0.5,0.6", "got 2"),
        ("kb:0.1,0.2", "kb takes 4 comma-separated number(s), got 2"),
        ("kb:0.1,x,0,0", "parameters must be numbers"),
        ("kb:nan,0,0,0", "parameters must be finite"),
        ("unified:-0.5", "xi must be >= 0"),
        ("unified-poly:0.5,0.1", "unified-poly takes 3 comma-separated number(s), got 2"),
        ("unified-poly:-1,0,0", "xi must be >= 0"),
        ("theta-poly:0,0,0,0", "theta-poly takes 3 comma-separated number(s), got 4"),
    ],
)
def test_lens_from_spec_errors(spec, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        lens_text.lens_from_spec(spec)
