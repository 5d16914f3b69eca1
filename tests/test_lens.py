"""The unified lens: closed forms, round trips, validity errors, jit and vmap."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import darswin_jax as dj
from darswin_jax import lens


@pytest.mark.parametrize("xi", [0.0, 0.25, 0.6, 1.0, 1.7])
def test_round_trip(xi):
    theta = np.linspace(0.0, math.radians(87.5), 200)
    if xi > 1:  # beyond the radius maximum at cos θ = -1/ξ the curve folds back; stay on the increasing branch
        theta = theta[np.cos(theta) > -1 / xi]
    radius = dj.unified_radius(theta, xi, focal=3.0)
    back = dj.unified_angle(radius, xi, focal=3.0)
    np.testing.assert_allclose(np.asarray(back), theta, atol=2e-6)


def test_closed_forms():
    theta = np.linspace(0.0, 1.4, 50)
    # ξ = 0 is perspective (tan), ξ = 1 stereographic (2 tan(θ/2)), in units of the focal length.
    np.testing.assert_allclose(np.asarray(dj.unified_radius(theta, 0.0)), np.tan(theta), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(dj.unified_radius(theta, 1.0)), np.tan(theta / 2), rtol=1e-5)


@pytest.mark.parametrize("xi", [0.0, 0.5, 1.0])
def test_focal_inscribes_fov_circle(xi):
    f = dj.focal_for_fov(xi, 175.0, 64)
    rim = dj.unified_radius(math.radians(87.5), xi, focal=f)
    assert float(rim) == pytest.approx(32.0, rel=1e-5)
    # the golden files' f_64 = 32 (ξ + cos θmax) / sin θmax
    t = math.radians(87.5)
    assert float(f) == pytest.approx(32 * (xi + math.cos(t)) / math.sin(t), rel=1e-5)  # float32


def test_jit_and_vmap():
    xis = jnp.linspace(0.0, 1.0, 5)
    theta = jnp.linspace(0.0, 1.5, 7)
    plain = np.stack([np.asarray(dj.unified_radius(theta, float(x))) for x in xis])
    mapped = jax.vmap(lambda x: dj.unified_radius(theta, x))(xis)
    jitted = jax.jit(jax.vmap(lambda x: dj.unified_angle(dj.unified_radius(theta, x), x)))(xis)
    np.testing.assert_allclose(np.asarray(mapped), plain, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jitted), np.broadcast_to(theta, (5, 7)), atol=2e-6)
    f = jax.jit(dj.focal_for_fov)(0.5)
    assert np.isfinite(float(f))


def test_lens_object_is_a_pytree():
    lenses = dj.UnifiedLens(jnp.array([0.0, 0.5, 1.0]))
    r = jax.vmap(lambda l: l.radius(1.0))(lenses)
    np.testing.assert_allclose(
        np.asarray(r), [math.tan(1.0), math.sin(1) / (math.cos(1) + 0.5), math.tan(0.5)], rtol=1e-6
    )
    assert isinstance(lenses, dj.RadialLens)
    assert float(dj.UnifiedLens(0.3).focal_for_fov(175.0, 64)) == pytest.approx(float(dj.focal_for_fov(0.3)))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: dj.check_lens(-0.1), "xi must be >= 0"),
        (lambda: dj.check_lens(float("nan")), "finite"),
        (lambda: dj.check_lens(0.5, 0.0), r"\(0, 360\)"),
        (lambda: dj.check_lens(0.5, 360.0), r"\(0, 360\)"),
        (lambda: dj.check_lens(0.0, 180.0), "valid domain"),
        (lambda: dj.check_lens(0.1, 200.0), "valid domain"),
        (lambda: dj.unified_radius(1.0, -0.5), "xi must be >= 0"),
        (lambda: dj.unified_radius(math.radians(100), 0.0), "outside the unified lens' domain"),
        (lambda: dj.unified_angle(-1.0, 0.5), ">= 0"),
        (lambda: dj.unified_angle(5.0, 2.0), "beyond the largest radius"),
        (lambda: dj.unified_angle(1.0, 0.5, focal=0.0), "focal length"),
        (lambda: dj.focal_for_fov(0.0, 190.0), "valid domain"),
        (lambda: lens.max_angle(400), r"\(0, 360\)"),
        (lambda: dj.UnifiedLens(0.0).check(185.0), "valid domain"),
    ],
)
def test_validity_errors(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_valid_edge_cases():
    dj.check_lens(0.0, 179.9)  # just inside the perspective limit
    dj.check_lens(1.0, 270.0)  # cos(135°) + 1 > 0
    dj.check_lens(0.5, 175.0)


def test_traced_values_are_not_checked():
    # Under jit the functions stay pure: a traced bad ξ gives a value, no Python error (callers validate first).
    out = jax.jit(lambda x: dj.unified_radius(0.5, x))(-0.1)
    assert out.shape == ()
