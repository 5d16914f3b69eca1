"""Ring angles, radii and the polar grid against the published model's golden values and closed forms; the g search."""

import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import darswin_jax as dj
from darswin_jax import sampling

THETA_MAX = math.radians(87.5)


@pytest.fixture(scope="module")
def rings(golden_dir):
    return np.load(golden_dir / "rings.npz")


def test_ring_angles_match_published_lookup_exactly(rings):
    # The reference floor look-up is reproduced bit for bit (the values are float32 numbers).
    np.testing.assert_array_equal(sampling.ring_angles_np("g"), rings["theta_g"])
    np.testing.assert_allclose(np.asarray(dj.ring_angles("g")), rings["theta_g"], atol=1e-7)
    np.testing.assert_array_equal(sampling.ring_angles_np("theta"), rings["theta_theta"])
    # arctan's last bit is the platform libm's: glibc 2.36 rounds ring 135 one ulp above the correctly rounded value
    # that the reference holds (checked at 200 bits), so "tan" is held to one ulp, not bit for bit.
    np.testing.assert_array_max_ulp(sampling.ring_angles_np("tan"), rings["theta_tan"], maxulp=1)


def test_exact_inverse_is_within_one_table_step(rings):
    exact = sampling.ring_angles_np("g", inverse="exact")
    g = sampling.g_function(exact, dj.G_PUBLISHED, theta_max=THETA_MAX)
    targets = np.arange(400) * sampling.g_function(THETA_MAX, dj.G_PUBLISHED, theta_max=THETA_MAX) / 400
    np.testing.assert_allclose(g, targets, atol=1e-12)
    diff = exact - rings["theta_g"]
    assert diff.min() >= -1e-7 and diff.max() <= THETA_MAX / 9999 + 1e-7  # floor look-up sits below, by < a step


@pytest.mark.parametrize("spacing", ["g", "theta", "tan"])
def test_ring_radii_match_golden(rings, spacing):
    for tag, xi in zip(rings["tags"], rings["xi"], strict=True):
        r = np.asarray(dj.ring_radii(xi, spacing=spacing))
        np.testing.assert_allclose(r, rings[f"r_{spacing}_{tag}"], atol=1e-4)
        assert r[0] == 0.0 and r[-1] == pytest.approx(32.0, abs=1e-5)


def test_polar_grid_matches_golden(rings):
    for tag, xi in zip(rings["tags"], rings["xi"], strict=True):
        grid = np.asarray(dj.polar_grid(xi))
        assert grid.shape == (400, 256, 2) and grid.dtype == np.float32
        np.testing.assert_allclose(grid[..., 0], rings[f"x_g_{tag}"], atol=1e-4)
        np.testing.assert_allclose(grid[..., 1], rings[f"y_g_{tag}"], atol=1e-4)


def test_polar_grid_theta_tan_closed_form(rings):
    # Not stored in full: they are r ⊗ (cos φ, sin φ) with the golden radii (golden README).
    for spacing in ("theta", "tan"):
        for tag, xi in zip(rings["tags"], rings["xi"], strict=True):
            grid = np.asarray(dj.polar_grid(xi, spacing=spacing))
            r = rings[f"r_{spacing}_{tag}"]
            np.testing.assert_allclose(grid[..., 0], r[:, None] * rings["cos_phi"].astype(np.float64), atol=1e-4)
            np.testing.assert_allclose(grid[..., 1], r[:, None] * rings["sin_phi"].astype(np.float64), atol=1e-4)


def test_ring_endpoints_and_monotone():
    for spacing in ("g", "theta", "tan"):
        theta = sampling.ring_angles_np(spacing)
        assert theta[0] == 0.0 and np.all(np.diff(theta) > 0)
        if spacing != "g":
            assert theta[-1] == pytest.approx(THETA_MAX, abs=1e-7)
        else:  # the endpoint G is not a ring: θ_399 = 87.4387° as published
            assert math.degrees(theta[-1]) == pytest.approx(87.4387, abs=1e-4)
    t = np.linspace(0, THETA_MAX, 10001)
    for params in (dj.G_PUBLISHED, dj.G_PAPER):
        g = sampling.g_function(t, params, theta_max=THETA_MAX)
        assert g[0] == 0 and np.all(np.diff(g) > 0)


def test_g_endpoint_value():
    # G = λ·b + (1 − λ) (published: 3.4385965)
    assert sampling.g_function(THETA_MAX, dj.G_PUBLISHED, theta_max=THETA_MAX) == pytest.approx(3.4385965, abs=1e-6)


def test_radii_vs_lens_curve():
    # Ring radii are the lens curve at the ring angles, scaled so the last ring lands on the image border.
    theta = sampling.ring_angles_np("g")
    for xi in (0.0, 0.3, 0.9):
        rho = np.sin(theta) / (np.cos(theta) + xi)
        np.testing.assert_allclose(np.asarray(dj.ring_radii(xi)), 32 * rho / rho[-1], rtol=2e-6, atol=1e-5)
        np.testing.assert_allclose(
            np.asarray(dj.ring_radii(xi, image_size=128)), 64 * rho / rho[-1], rtol=2e-6, atol=2e-5
        )


def test_grid_options():
    grid = dj.polar_grid(0.4, radius_cuts=8, azimuth_cuts=16, samples_per_patch=(5, 2), image_size=32)
    assert grid.shape == (40, 32, 2)
    r = np.hypot(grid[..., 0], grid[..., 1])
    np.testing.assert_allclose(r.max(), 16.0, rtol=1e-6)
    phi = np.arctan2(grid[-1, :, 1], grid[-1, :, 0]) % (2 * np.pi)
    np.testing.assert_allclose(phi, 2 * np.pi * np.arange(32) / 32, atol=1e-5)


def test_jit_vmap_and_no_retrace():
    xis = jnp.array([0.0, 0.35, 1.0])
    plain = np.stack([np.asarray(dj.polar_grid(float(x))) for x in xis])
    traces = []

    def grid(xi):
        traces.append(1)
        return dj.polar_grid(xi)

    jitted = jax.jit(jax.vmap(grid))
    np.testing.assert_allclose(np.asarray(jitted(xis)), plain, atol=1e-5)
    jitted(xis + 0.01)
    assert len(traces) == 1


@pytest.mark.slow
def test_sample_polar_matches_golden(golden_dir):
    gd = np.load(golden_dir / "gather.npz")
    fn = jax.jit(dj.sample_polar)
    for tag, xi in zip(gd["tags"], gd["xi"], strict=True):
        np.testing.assert_allclose(np.asarray(fn(gd["image"], xi)), gd[f"polar_{tag}"], atol=1e-4)
    batch = jax.vmap(dj.sample_polar)(jnp.stack([gd["image"]] * 3), jnp.asarray(gd["xi"], jnp.float32))
    for b, tag in enumerate(gd["tags"]):
        np.testing.assert_allclose(np.asarray(batch[b]), gd[f"polar_{tag}"], atol=1e-4)
    # ring 0 is the mean of the 4 centre pixels
    centre = gd["image"][31:33, 31:33].mean((0, 1))
    np.testing.assert_allclose(np.asarray(fn(gd["image"], 0.5))[0], np.broadcast_to(centre, (256, 3)), atol=1e-6)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: dj.ring_angles("log"), "unknown spacing"),
        (lambda: dj.ring_angles("g", inverse="newton"), "unknown g inverse"),
        (lambda: dj.ring_angles("g", num_rings=0), "positive integer"),
        (lambda: dj.ring_angles("g", fov_deg=361), r"\(0, 360\)"),
        (lambda: dj.ring_angles("tan", fov_deg=190), "below 180"),
        (lambda: dj.polar_grid(-0.2), "xi must be >= 0"),
        (lambda: dj.polar_grid(0.0, fov_deg=185.0), "valid domain"),
        (lambda: dj.polar_grid(0.5, samples_per_patch=(25,)), "samples_per_patch"),
        (lambda: dj.sample_polar(np.zeros((8, 64, 64, 3), np.float32), 0.5), "one image"),
        (lambda: dj.sample_polar(np.zeros((64, 32, 3), np.float32), 0.5), "square"),
        (lambda: dj.sample_polar(np.zeros((64, 64, 3), np.float32), 0.5, image_size=32), "does not match"),
        (lambda: sampling.g_objective("nope"), "unknown g constant set"),
        (lambda: dj.search_g_params(grid={"q": [1.0]}), "unknown search axes"),
    ],
)
def test_errors(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_objective_of_the_two_constant_sets():
    # reference_notes §2: about 3.31 (published) and 4.43 (paper), so the published set is the better one.
    assert dj.g_objective(dj.G_PUBLISHED) == pytest.approx(3.31, abs=0.02)
    assert dj.g_objective(dj.G_PAPER) == pytest.approx(4.43, abs=0.02)
    assert dj.g_objective("published") < dj.g_objective("paper")


def test_objective_against_finite_differences():
    # A second implementation of eq. 6: numerical derivatives of P(θ) and g(θ) on a fine grid.
    theta = np.linspace(0, THETA_MAX, 200001)
    for params in (dj.G_PUBLISHED, dj.G_PAPER, dj.GParams(0.5, 3.0, 2.0, 4.0)):
        g = sampling.g_function(theta, params, theta_max=THETA_MAX)
        total = 0.0
        for xi in (0.0, 1.0):
            p = np.sin(theta) / (np.cos(theta) + xi)
            p = p / p[-1]
            total += np.max(np.diff(p) / np.diff(g))
        assert dj.g_objective(params) == pytest.approx(total, rel=2e-3)


def test_search_equals_brute_force_on_a_sub_grid():
    grid = {"lam": np.linspace(0, 1, 4), "m": np.linspace(1, 20, 5), "n": np.linspace(0.5, 5, 4), "b": [2.0, 6.0, 10.0]}
    result = dj.search_g_params(grid=grid)
    brute = {
        (lam, m, n, b): dj.g_objective(dj.GParams(lam, m, n, b), num_theta=1001)
        for lam in grid["lam"]
        for m in grid["m"]
        for n in grid["n"]
        for b in grid["b"]
    }
    best = min(brute, key=brute.get)
    np.testing.assert_allclose(tuple(result.best), best)
    assert result.objectives.shape == (4, 5, 4, 3)
    expected = np.array(list(brute.values())).reshape(4, 5, 4, 3)
    assert np.array_equal(np.isfinite(result.objectives), np.isfinite(expected))
    finite = np.isfinite(expected)
    np.testing.assert_allclose(result.objectives[finite], expected[finite], rtol=1e-4)
    assert np.isfinite(result.objectives[0, 0]).all()  # λ = 0, m = 1 is g = θ/a: finite for every n and b


def test_full_search_beats_both_published_sets():
    result = dj.search_g_params()
    assert result.grid_shape == (10, 60, 20, 20)
    assert result.objective <= dj.g_objective(dj.G_PUBLISHED) + 1e-9
    # both constant sets lie on the grid (reference_notes §2)
    axes = sampling.g_search_grid(20)
    for params in (dj.G_PUBLISHED, dj.G_PAPER):
        for key, value in params._asdict().items():
            assert np.min(np.abs(axes[key] - value)) < 2e-3, (key, value)


def test_search_command():
    out = subprocess.run(
        [sys.executable, "-m", "darswin_jax.sampling", "search", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(out.stdout)
    assert report["published"]["objective"] == pytest.approx(3.31, abs=0.02)
    assert report["paper"]["objective"] == pytest.approx(4.43, abs=0.02)
    assert report["best"]["objective"] <= report["published"]["objective"]
    assert report["grid_points"] == 240_000


def test_sparsity_story():
    # Fig. 3: the theta spacing leaves holes at low distortion, tan at high; g is a compromise (reference_notes §2).
    gap = {s: (float(dj.sparsity(0.0, spacing=s)), float(dj.sparsity(1.0, spacing=s))) for s in ("g", "theta", "tan")}
    assert gap["theta"][0] == pytest.approx(2.58, abs=0.01) and gap["tan"][1] == pytest.approx(0.96, abs=0.01)
    assert gap["g"][0] == pytest.approx(0.665, abs=0.002) and gap["g"][1] == pytest.approx(0.22, abs=0.002)
    assert max(gap["g"]) < min(max(gap["theta"]), max(gap["tan"]))
    gaps = dj.sample_gaps(0.5)
    assert float(gaps["azimuthal"]) == pytest.approx(2 * 32 * math.sin(math.pi / 256), rel=1e-5)
    assert jax.jit(dj.sparsity)(0.5).shape == ()
