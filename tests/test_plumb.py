"""Plumb-line evidence (darswin_jax.plumb) against closed forms: the curvature a straight line takes through a lens
(the line projected point by point with the lens' own curve), the isophote curvature of a disc, the cost's minimum
on rendered straight edges, and the ring orientations of radial and concentric stripes."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import lens, plumb

FOV = 175.0
HALF = math.radians(FOV) / 2


def _project(points, xi):
    """Image coordinates (rim r = 1 at θ_max) of 3D points through the unified lens ξ, via lens.UnifiedLens."""
    d = points / np.linalg.norm(points, axis=-1, keepdims=True)
    theta = np.arccos(d[:, 2])
    curve = lens.UnifiedLens(xi)
    r = curve.radius_np(theta) / curve.radius_np(np.array([HALF]))[0]
    phi = np.arctan2(d[:, 1], d[:, 0])
    return r * np.cos(phi), r * np.sin(phi)


@pytest.mark.parametrize("xi", [0.0, 0.4, 1.0, 2.5])
def test_straight_curvature_is_the_curvature_of_a_projected_line(xi):
    size = 256
    s = np.linspace(-1.0, 1.0, 4001)
    lines = [
        ((0.5, -0.4, 0.6), (0.3, 0.8, 0.2)),
        ((-0.2, 0.3, 0.2), (1.0, 0.1, -0.3)),
        ((0.1, 0.6, 0.9), (0.2, -0.1, 1)),
    ]
    for origin, direction in lines:
        x, y = _project(np.asarray(origin) + s[:, None] * np.asarray(direction), xi)
        px, py = x * size / 2, y * size / 2  # pixels
        dx, dy, ddx, ddy = np.gradient(px), np.gradient(py), np.gradient(np.gradient(px)), np.gradient(np.gradient(py))
        speed = np.hypot(dx, dy)
        i = np.arange(400, 3601, 400)
        i = i[np.hypot(x[i], y[i]) < 0.97]
        tx, ty = dx[i] / speed[i], dy[i] / speed[i]
        nx, ny = -ty, tx  # the left normal; the curve bends towards it by the signed curvature
        kappa = (dx[i] * ddy[i] - dy[i] * ddx[i]) / speed[i] ** 3
        edges = {"x": jnp.asarray(x[i], jnp.float32), "y": jnp.asarray(y[i], jnp.float32), "tx": jnp.asarray(tx),
                 "ty": jnp.asarray(ty), "nx": jnp.asarray(nx), "ny": jnp.asarray(ny), "size": size}  # fmt: skip
        got = np.asarray(plumb.straight_curvature(edges, xi, fov_deg=FOV, step_px=1.0))
        np.testing.assert_allclose(got, kappa, rtol=0.03, atol=2e-4)


def test_the_isophote_curvature_of_a_disc_is_one_over_its_radius():
    size, radius = 128, 30.0
    t = np.arange(size) - (size - 1) / 2
    r = np.hypot(t[:, None], t[None, :])
    gray = 1.0 / (1.0 + np.exp((r - radius) / 1.0))  # a bright disc, a soft edge at 30 px
    edges = plumb.edge_elements(jnp.asarray(gray), sigma=1.0, count=200, margin_px=0.0)
    assert float(jnp.min(edges["weight"])) > 0
    np.testing.assert_allclose(np.asarray(edges["kappa"]), 1.0 / radius, rtol=0.08)
    # The edge direction is tangent to the circle: perpendicular to the radius.
    x, y = np.asarray(edges["x"]), np.asarray(edges["y"])
    radial = (x * np.asarray(edges["tx"]) + y * np.asarray(edges["ty"])) / np.hypot(x, y)
    assert np.abs(radial).max() < 0.05


def _render_planes(xi, size=256, normals=None, width=0.01):
    """A fisheye through unified ξ of a world split by planes through the camera: every edge is a straight line
    (a great circle of the viewing sphere), drawn smooth (tanh over 0.01 rad)."""
    t = np.linspace(-1.0, 1.0, size)
    x, y = np.meshgrid(t, t)
    rmax = lens.UnifiedLens(xi).radius_np(np.array([HALF]))[0]
    theta = lens.UnifiedLens(xi).angle_np(np.hypot(x, y) * rmax)
    phi = np.arctan2(y, x)
    d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(12, 3)) if normals is None else normals
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    gray = sum(np.tanh((d @ n) / width) * w for n, w in zip(normals, rng.uniform(0.2, 1.0, len(normals)), strict=True))
    return np.where(np.hypot(x, y) <= 1.0, gray, 0.0).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("sigma", "count", "candidates"))
def _cost(gray, sigma, count, candidates):
    """The plumb-line cost of each candidate, compiled (eager, it dispatches a few hundred operations one by one)."""
    edges = plumb.edge_elements(gray, sigma=sigma, count=count)
    return plumb.edge_curvature_cost(edges, candidates, fov_deg=FOV)


@pytest.mark.parametrize("xi", [0.1, 0.5, 0.9])
def test_the_cost_is_least_at_the_lens_that_drew_the_straight_edges(xi):
    candidates = tuple(float(c) for c in np.round(np.arange(0.0, 1.51, 0.05), 2))
    cost = np.asarray(_cost(jnp.asarray(_render_planes(xi)), 1.5, 4096, candidates))
    assert abs(candidates[cost.argmin()] - xi) <= 0.05 + 1e-9
    assert cost.max() - cost.min() > 0.005  # a minimum, not a flat curve's noise


def test_the_cost_of_an_image_without_edges_is_zero_not_nan():
    cost = np.asarray(_cost(jnp.zeros((64, 64)), 1.0, 100, (0.0, 1.0)))
    np.testing.assert_array_equal(cost, 0.0)


def test_ring_orientation_of_radial_and_concentric_stripes():
    size = 128
    t = np.linspace(-1.0, 1.0, size)
    x, y = np.meshgrid(t, t)
    r, phi = np.hypot(x, y), np.arctan2(y, x)
    spokes = np.cos(24 * phi)  # edges along the radius: every gradient tangential
    rings = np.cos(60 * r)  # edges along the circles: every gradient radial
    rings_n = 4
    a = np.asarray(plumb.ring_orientation(jnp.asarray(spokes), sigma=1.0, rings=rings_n))
    b = np.asarray(plumb.ring_orientation(jnp.asarray(rings), sigma=1.0, rings=rings_n))
    assert a.shape == b.shape == (3 * rings_n,)
    assert np.all(a[1:rings_n] < -0.9) and np.all(b[1:rings_n] > 0.9)  # the innermost ring of spokes aliases
    assert np.all(np.abs(b[rings_n : 2 * rings_n]) < 0.1)


def test_blur_and_features_compile_and_batch():
    gray = jnp.asarray(np.random.default_rng(1).normal(size=(3, 64, 64)), jnp.float32)
    blurred = jax.jit(jax.vmap(lambda g: plumb.gaussian_blur(g, 2.0)))(gray)
    assert blurred.shape == gray.shape and float(blurred.std()) < 0.5 * float(gray.std())
    with pytest.raises(ValueError, match="square"):
        plumb.edge_elements(jnp.zeros((8, 9)), sigma=1.0)
