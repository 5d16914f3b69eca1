"""The lens families (lens.RadialLens): closed forms, round trips, folds, validity errors, jit, vmap and gradients,
and the unified lens bit-identical to the ξ path."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import darswin_jax as dj
from darswin_jax import lens, sampling
from darswin_jax.data import fisheye_from_panorama, fisheye_rays, panorama_rays

# A few Kannala-Brandt lenses valid over wide fields of view: mild, strong barrel, and with higher-order terms.
KB_LENSES = (
    dj.KannalaBrandt(0.0035, 0.0007, -0.0021, 0.0002),
    dj.KannalaBrandt(-0.05, 0.004, -0.0002, 0.0),
    dj.KannalaBrandt(0.08, -0.02, 0.003, -0.0002),
)

# The radial part of KITTI-360's image_02 (calibration/image_02.yaml: xi, k1, k2), a unified polynomial below ξ = 1
# with a fold of its own (k2 < 0), and WoodScape's FV camera (scripts/calibration/front.json of valeoai/WoodScape:
# k1..k4 = 339.749, -31.988, 48.275, -7.201 px) over its k1.
KITTI_02 = dj.UnifiedPolynomial(2.2134047507854890, 1.6798235660113681e-02, 1.6548773243373522)

WOODSCAPE_FV = dj.ThetaPolynomial(-31.988 / 339.749, 48.275 / 339.749, -7.201 / 339.749)

POLY_LENSES = (KITTI_02, dj.UnifiedPolynomial(0.8, 0.05, -0.004), WOODSCAPE_FV, dj.ThetaPolynomial(0.05, -0.08, 0.005))

# (lens, field of view in degrees over which it is tested)
LENSES = (
    (dj.UnifiedLens(0.6), 175.0),
    (dj.Equidistant(), 340.0),
    (dj.Equisolid(), 340.0),
    (dj.Stereographic(), 340.0),
    *((kb, 200.0) for kb in KB_LENSES),
    (KITTI_02, 220.0),
    (POLY_LENSES[1], 200.0),
    (WOODSCAPE_FV, 340.0),
    (POLY_LENSES[3], 200.0),
)

IDS = [f"{type(c).__name__}-{i}" for i, (c, _) in enumerate(LENSES)]


def _slope(curve, theta):
    """dr/dθ in float64 by central differences (the conditioning of the inverse)."""
    h = 1e-6
    return (curve.radius_np(theta + h) - curve.radius_np(np.maximum(theta - h, 0.0))) / (
        theta + h - np.maximum(theta - h, 0.0)
    )


@dj.register_lens
@dataclasses.dataclass(frozen=True)
class _Orthographic(dj.RadialLens):
    """A family written outside the package: r = sin θ, up to 90°; everything else from the base class."""

    def radius(self, theta):
        return jnp.sin(jnp.asarray(theta, jnp.float32))

    def angle(self, radius):
        return jnp.arcsin(jnp.asarray(radius, jnp.float32))

    def max_angle(self):
        return math.pi / 2


def _fold_by_sampling(curve, hi=math.pi - 1e-3):
    """The first angle where r(θ) stops increasing, by dense float64 sampling (independent of max_angle)."""
    theta = np.linspace(0.0, hi, 2_000_001)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = curve.radius_np(theta)
    rising = np.diff(r) > 0
    return theta[np.argmin(rising)] if not rising.all() else hi


@pytest.mark.parametrize("xi", [0.0, 0.25, 0.6, 1.0, 1.7])
def test_round_trip(xi):
    theta = np.linspace(0.0, math.radians(87.5), 200)
    if xi > 1:  # beyond the radius maximum at cos θ = -1/ξ the curve folds back; stay on the increasing branch
        theta = theta[np.cos(theta) > -1 / xi]
    radius = dj.unified_radius(theta, xi, focal=3.0)
    back = dj.unified_angle(radius, xi, focal=3.0)
    np.testing.assert_allclose(np.asarray(back), theta, atol=2e-6)


def test_unified_closed_forms():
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


@pytest.mark.slow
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


@pytest.mark.parametrize("curve, fov", LENSES, ids=IDS)
def test_round_trip_over_the_fov(curve, fov):
    curve.check(fov)
    theta = np.linspace(0.0, math.radians(fov) / 2, 1001)
    # float32: the error in θ is a few float32 ulps of r over the slope (the inverse's conditioning).
    back = np.asarray(curve.angle(curve.radius(theta.astype(np.float32))), np.float64)
    tol = 1e-6 * np.maximum(theta, 1.0) / np.minimum(_slope(curve, theta), 1.0)
    assert np.all(np.abs(back - theta) <= tol), np.max(np.abs(back - theta) / tol)
    # float64 host twins: exact to ~1e-12.
    np.testing.assert_allclose(curve.angle_np(curve.radius_np(theta)), theta, atol=1e-11)
    # ... and they agree with the jnp functions.
    np.testing.assert_allclose(np.asarray(curve.radius(theta)), curve.radius_np(theta), rtol=2e-6, atol=1e-7)


def test_family_closed_forms():
    theta = np.linspace(0.0, math.radians(170), 200)
    np.testing.assert_array_equal(dj.Equidistant().radius_np(theta), theta)
    np.testing.assert_allclose(dj.Equisolid().radius_np(theta), 2 * np.sin(theta / 2), rtol=1e-15)
    np.testing.assert_allclose(dj.Stereographic().radius_np(theta), 2 * np.tan(theta / 2), rtol=1e-15)
    for curve, closed in (
        (dj.Equidistant(), theta),
        (dj.Equisolid(), 2 * np.sin(theta / 2)),
        (dj.Stereographic(), 2 * np.tan(theta / 2)),
    ):
        np.testing.assert_allclose(np.asarray(curve.radius(theta)), closed, rtol=2e-6, atol=1e-7)
    # The stereographic lens is the unified lens at ξ = 1 at twice the focal length; KB with k = 0 is equidistant.
    t = theta[theta < math.radians(175)]
    np.testing.assert_allclose(dj.Stereographic().radius_np(t), 2 * dj.UnifiedLens(1.0).radius_np(t), rtol=1e-12)
    np.testing.assert_allclose(dj.KannalaBrandt().radius_np(theta), theta, rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(dj.KannalaBrandt().angle(theta)), theta, rtol=1e-6, atol=1e-7)


@pytest.mark.slow
def test_kannala_brandt_jit_vmap_grad():
    batch = dj.KannalaBrandt(*(jnp.asarray(c, jnp.float32) for c in np.array([kb.coeffs() for kb in KB_LENSES]).T))
    radius = jnp.linspace(0.0, 2.0, 11)
    mapped = jax.jit(jax.vmap(lambda c: c.angle(radius)))(batch)
    one_by_one = np.stack([np.asarray(kb.angle(radius)) for kb in KB_LENSES])
    np.testing.assert_allclose(np.asarray(mapped), one_by_one, rtol=1e-6)  # XLA's fusions round differently
    kb = KB_LENSES[2]
    # d θ / d r = 1 / r'(θ); d θ / d k1 = −θ³ / r'(θ) (the implicit function), against float64 differences.
    theta = float(kb.angle(1.2))
    slope = float(_slope(kb, np.float64(theta)))
    assert float(jax.grad(kb.angle)(1.2)) == pytest.approx(1 / slope, rel=1e-5)
    assert float(jax.jit(jax.grad(kb.angle))(1.2)) == pytest.approx(1 / slope, rel=1e-5)
    d_k1 = jax.grad(lambda k1: dj.KannalaBrandt(k1, kb.k2, kb.k3, kb.k4).angle(1.2))(kb.k1)
    eps = 1e-5
    numeric = (
        dj.KannalaBrandt(kb.k1 + eps, kb.k2, kb.k3, kb.k4).angle_np(1.2)
        - dj.KannalaBrandt(kb.k1 - eps, kb.k2, kb.k3, kb.k4).angle_np(1.2)
    ) / (2 * eps)
    assert float(d_k1) == pytest.approx(float(numeric), rel=1e-4)
    # The inverse near a fold: exact to float32 where check() accepts the FOV.
    folding = dj.KannalaBrandt(-0.3)
    fold = folding.max_angle()
    assert math.degrees(fold) == pytest.approx(math.degrees(math.sqrt(1 / 0.9)), rel=1e-9)
    folding.check(2 * math.degrees(fold) * 0.99)
    theta = np.linspace(0.0, fold * 0.99, 500)
    r = folding.radius_np(theta)
    np.testing.assert_allclose(folding.radius_np(folding.angle_np(r)), r, rtol=2.0**-24, atol=0)


def test_lens_objects_are_pytrees():
    for curve, _ in LENSES:
        leaves, tree = jax.tree.flatten(curve)
        assert jax.tree.unflatten(tree, leaves) == curve
        assert isinstance(curve, dj.RadialLens)
    assert dj.as_lens(0.3) == dj.UnifiedLens(0.3)
    assert dj.as_lens(KB_LENSES[0]) is KB_LENSES[0]


@pytest.mark.slow
@pytest.mark.parametrize("xi", [0.0, 0.37, 1.0, 1.7])
def test_unified_lens_is_bit_identical_to_the_xi_path(xi):
    image = np.random.default_rng(0).uniform(size=(64, 64, 3)).astype(np.float32)
    via = dj.UnifiedLens(xi)
    for spacing in ("g", "theta", "tan"):
        np.testing.assert_array_equal(dj.ring_radii(via, spacing=spacing), dj.ring_radii(xi, spacing=spacing))
    # The formula of the ξ path before lenses, 32 · sin θ_i (cos θ_n + ξ) / (sin θ_n (cos θ_i + ξ)),
    # with the float64 ring angles' trigonometry from the host.
    theta = sampling.ring_angles_np("g")
    sin_t, cos_t = (jnp.asarray(f(theta), jnp.float32) for f in (np.sin, np.cos))
    sin_n, cos_n = np.float32(np.sin(theta[-1])), np.float32(np.cos(theta[-1]))
    x = jnp.asarray(xi, jnp.float32)
    np.testing.assert_array_equal(dj.ring_radii(via), 32.0 * (sin_t * (cos_n + x)) / (sin_n * (cos_t + x)))
    np.testing.assert_array_equal(dj.polar_grid(via), dj.polar_grid(xi))
    np.testing.assert_array_equal(dj.sample_polar(image, via), dj.sample_polar(image, xi))
    np.testing.assert_array_equal(dj.knn_table(via), dj.knn_table(xi))
    batch = jnp.asarray([xi, xi], jnp.float32)
    np.testing.assert_array_equal(jax.vmap(dj.knn_table)(dj.UnifiedLens(batch)), jax.vmap(dj.knn_table)(batch))
    rng = np.random.default_rng(1)
    pano = (rng.uniform(size=(64, 128, 3)) * 255).astype(np.uint8)
    depth = rng.uniform(0.5, 9.0, size=(64, 128)).astype(np.float32)
    for options in ({"yaw_deg": 30.0}, {"pitch_deg": 10.0, "roll_deg": 5.0}, {"yaw_deg": 30.0, "reference": True}):
        for a, b in zip(
            fisheye_from_panorama(pano, depth, via, render_size=128, **options),
            fisheye_from_panorama(pano, depth, xi, render_size=128, **options),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_ring_radii_follow_any_lens():
    theta = lens.max_angle(200.0) * np.arange(400) / 399  # the "theta" spacing's rings, both ends included
    for curve, _ in LENSES[1:]:
        radii = np.asarray(dj.ring_radii(curve, spacing="theta", fov_deg=200.0))
        expected = 32 * curve.radius_np(theta) / curve.radius_np(theta[-1])
        np.testing.assert_allclose(radii, expected, rtol=2e-6, atol=2e-5)
        assert np.all(np.diff(radii) > 0)
    # A batch of Kannala-Brandt lenses through jit and vmap, as one lens at a time.
    batch = dj.KannalaBrandt(*(jnp.asarray(c, jnp.float32) for c in np.array([kb.coeffs() for kb in KB_LENSES]).T))
    mapped = jax.jit(jax.vmap(lambda c: dj.ring_radii(c, fov_deg=200.0)))(batch)
    for row, kb in zip(np.asarray(mapped), KB_LENSES, strict=True):
        np.testing.assert_allclose(row, dj.ring_radii(kb, fov_deg=200.0), rtol=1e-6, atol=1e-6)
    tables = jax.jit(jax.vmap(lambda c: dj.knn_table(c, fov_deg=200.0)))(batch)
    for table, kb in zip(np.asarray(tables), KB_LENSES, strict=True):
        own = np.asarray(dj.knn_table(kb, fov_deg=200.0))
        assert (np.sort(table, -1) == np.sort(own, -1)).mean() > 0.999  # equal up to ties


@pytest.mark.parametrize("curve, fov", LENSES, ids=IDS)
def test_fisheye_rays_are_where_the_lens_says(curve, fov):
    fov = min(fov, 200.0)
    rays, inside = fisheye_rays(curve, fov_deg=fov, size=33)
    t = np.linspace(-1.0, 1.0, 33)
    r = np.hypot(t[None, :], t[:, None])
    theta = np.arccos(-rays[..., 2])  # the camera looks along −z
    # The FOV circle r = 1 is θ = FOV/2: r = ρ(θ) / ρ(FOV/2).
    expected = curve.radius_np(theta) / curve.radius_np(np.float64(math.radians(fov) / 2))
    np.testing.assert_allclose(expected[inside], r[inside], atol=1e-7)


@pytest.mark.parametrize(
    "curve, fov",
    [(dj.Equidistant(), 190.0), (dj.Equisolid(), 190.0), (KB_LENSES[1], 190.0), (dj.UnifiedLens(0.2), 175.0)],
    ids=["equidistant", "equisolid", "kb", "unified"],
)
def test_synthesised_fisheye_read_back_through_the_same_lens(curve, fov):
    # A panorama whose red channel is (1 + cos θ) / 2 of each ray's angle θ from the forward axis −z (smooth at θ = 0):
    # a fisheye made through a lens and sampled on that lens' polar grid sees, on ring i, the ring's angle θ_i.
    rays = panorama_rays(512, 1024)
    red = (1 - rays[..., 2]) / 2
    rgb = np.stack([red, np.zeros_like(red), np.zeros_like(red)], -1).astype(np.float32)
    depth = np.ones(red.shape, np.float32)
    fish, _, _ = fisheye_from_panorama(rgb, depth, curve, fov_deg=fov, size=256, render_size=256)
    expected = (1 + np.cos(sampling.ring_angles_np("theta", fov_deg=fov)))[:, None] / 2
    inner = slice(0, 390)  # the outermost rings blend in the black border outside the FOV circle
    seen = np.asarray(dj.sample_polar(fish, curve, spacing="theta", fov_deg=fov))[..., 0]
    error = np.abs(seen - expected)[inner]
    assert error.max() < 1e-3, error.max()
    # The same fisheye read through a different lens sees the rays elsewhere.
    other = dj.Stereographic() if not isinstance(curve, dj.Stereographic) else dj.Equidistant()
    wrong = np.asarray(dj.sample_polar(fish, other, spacing="theta", fov_deg=fov))[..., 0]
    assert np.abs(wrong - expected)[inner].max() > 10 * error.max()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: dj.KannalaBrandt(-0.3).check(175.0), r"not monotone over a 175 deg .* folds at theta = 60\.3951 deg"),
        (lambda: dj.ring_radii(dj.KannalaBrandt(-0.3)), r"folds at theta = 60\.3951 deg"),
        (lambda: dj.knn_table(dj.KannalaBrandt(0.1, -0.2)), "folds at theta"),
        (lambda: dj.KannalaBrandt(float("nan")).check(), "k1 must be finite"),
        (lambda: dj.KannalaBrandt(0.0, 0.0, float("inf")).radius(1.0), "k3 must be finite"),
        (lambda: dj.KannalaBrandt(np.ones(4)).check(), r"share one shape.*k1: \(4,\)"),
        (lambda: dj.KannalaBrandt.from_coeffs(np.zeros(5)), "pinhole model"),
        (lambda: dj.KannalaBrandt.from_coeffs(np.zeros((2, 3))), r"shape \(4,\)"),
        (lambda: dj.KannalaBrandt(0.1).angle(100.0), "beyond the largest radius"),
        (lambda: dj.Equisolid().angle(2.5), "beyond the largest radius"),
        (lambda: dj.Equidistant().radius(-0.1), ">= 0"),
        (lambda: dj.Equidistant().check(360.0), r"\(0, 360\)"),
        (lambda: dj.UnifiedLens(2.0).check(250.0), r"folds at theta = 120 deg"),
        (lambda: dj.knn_table(dj.KannalaBrandt(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))), "one lens"),
        (lambda: fisheye_rays(dj.KannalaBrandt(-0.3), fov_deg=175.0), "folds at theta"),
    ],
)
def test_bad_lenses_raise(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_as_lens_refuses_non_lenses():
    with pytest.raises(TypeError, match="RadialLens"):
        dj.as_lens("equidistant")
    with pytest.raises(ValueError, match="concrete lens"):
        jax.jit(lambda k: lens.host_lens(dj.KannalaBrandt(k)))(0.1)


@pytest.mark.slow
def test_a_new_family_plugs_in_with_three_methods():
    ortho = _Orthographic()
    with pytest.raises(ValueError, match="folds at theta = 90 deg"):
        ortho.check(185.0)
    theta = lens.max_angle(170.0) * np.arange(400) / 399
    radii = np.asarray(dj.ring_radii(ortho, spacing="theta", fov_deg=170.0))
    np.testing.assert_allclose(radii, 32 * np.sin(theta) / np.sin(theta[-1]), rtol=2e-6, atol=2e-5)
    assert np.asarray(dj.knn_table(ortho, fov_deg=170.0)).shape == (4096, 4)
    rays, inside = fisheye_rays(ortho, fov_deg=170.0, size=33)
    t = np.linspace(-1.0, 1.0, 33)
    r = np.hypot(t[None, :], t[:, None])
    np.testing.assert_allclose(np.sin(np.arccos(-rays[..., 2]))[inside], (r * np.sin(theta[-1]))[inside], atol=1e-6)


def test_lens_classes_have_distinct_tree_structures():
    # jit caches compilations by tree structure: two lens families must never share one. (Under JAX 0.10.2
    # `register_dataclass` made Equidistant() and Stereographic() structures compare equal, and evaluate.py then,
    # now and again, scored the stereographic set with the equidistant compilation.)
    lenses = [dj.Equidistant(), dj.Equisolid(), dj.Stereographic(), dj.UnifiedLens(0.5), dj.KannalaBrandt(0.1, 0, 0, 0)]
    lenses += [dj.UnifiedPolynomial(0.5, 0.0, 0.0), dj.ThetaPolynomial(0.1, 0.0, 0.0)]
    lenses.append(_Orthographic())  # a family registered outside the package, as docs/lenses.md says
    for i, a in enumerate(lenses):
        for b in lenses[i + 1 :]:
            assert jax.tree.structure(a) != jax.tree.structure(b), (a, b)
    # a jitted function of the lens sees each family's own curve, called in turn and again
    f = jax.jit(lambda curve: curve.radius(jnp.float32(1.0)))
    want = {type(c).__name__: float(c.radius_np(np.float64(1.0))) for c in lenses}
    for _ in range(2):
        for c in lenses:
            assert float(f(c)) == pytest.approx(want[type(c).__name__], rel=1e-6), c
    # leaves, key paths and vmap are as before
    assert jax.tree.leaves(dj.KannalaBrandt(0.1, 0.2, 0.3, 0.4)) == [0.1, 0.2, 0.3, 0.4]
    assert jax.tree.leaves(dj.Stereographic()) == []
    ((path, _),) = jax.tree_util.tree_flatten_with_path(dj.UnifiedLens(0.5))[0]
    assert path == (jax.tree_util.GetAttrKey("xi"),)


def test_polynomial_families_closed_forms():
    theta = np.linspace(0.0, math.radians(110), 300)
    # MEI's radial part from the sphere, as camodocal projects: x_s = (sin θ, 0, cos θ), m = x_s / (z_s + ξ), then
    # the radial factor 1 + k1 m² + k2 m⁴ (CataCamera::spaceToPlane and distortion, without p1 p2).
    xi, k1, k2 = 2.2134047507854890, 1.6798235660113681e-02, 1.6548773243373522
    m = np.sin(theta) / (np.cos(theta) + xi)
    np.testing.assert_allclose(KITTI_02.radius_np(theta), m * (1 + k1 * m**2 + k2 * m**4), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(KITTI_02.radius(theta)), m * (1 + k1 * m**2 + k2 * m**4), rtol=2e-6)
    np.testing.assert_allclose(KITTI_02.plane_radius_np(theta), m, rtol=1e-15)
    # WoodScape's rho(theta) = k1 θ + k2 θ² + k3 θ³ + k4 θ⁴ px (calibration_readme.txt) is k1 · r(θ).
    rho = 339.749 * theta - 31.988 * theta**2 + 48.275 * theta**3 - 7.201 * theta**4
    lens_fv, focal = dj.ThetaPolynomial.from_woodscape(339.749, -31.988, 48.275, -7.201)
    assert lens_fv == WOODSCAPE_FV and focal == 339.749
    np.testing.assert_allclose(WOODSCAPE_FV.radius_np(theta, focal), rho, rtol=1e-13)
    # Without the polynomial they are the unified lens and the equidistant lens.
    for xi in (0.0, 0.6, 1.0, 2.5):
        t = theta[np.cos(theta) + xi > 0.05]
        np.testing.assert_allclose(dj.UnifiedPolynomial(xi).radius_np(t), dj.UnifiedLens(xi).radius_np(t), rtol=1e-15)
        assert dj.UnifiedPolynomial(xi).max_angle() == pytest.approx(dj.UnifiedLens(xi).max_angle(), rel=1e-12)
    np.testing.assert_array_equal(dj.ThetaPolynomial().radius_np(theta), theta)


@pytest.mark.parametrize(
    "curve, fold_deg",
    [
        (dj.UnifiedPolynomial(2.0), 120.0),  # m folds at cos θ = −1/ξ
        (KITTI_02, math.degrees(math.acos(-1 / 2.2134047507854890))),  # k1, k2 > 0 keep m's fold
        (dj.UnifiedPolynomial(0.5, 0.0, -0.02), None),  # dr/dm = 1 + 5 k2 m⁴ = 0 folds it first
        (dj.UnifiedPolynomial(1.5, -0.3, 0.0), None),  # ... also before m's fold for ξ > 1
        (dj.ThetaPolynomial(-0.3), math.degrees(1 / 0.6)),  # r' = 1 − 0.6 θ
        (dj.ThetaPolynomial(0.05, -0.08, 0.005), None),
    ],
)
def test_polynomial_folds_are_found(curve, fold_deg):
    found = math.degrees(curve.max_angle())
    assert found == pytest.approx(math.degrees(_fold_by_sampling(curve)), abs=1e-4)
    if fold_deg is not None:
        assert found == pytest.approx(fold_deg, abs=1e-9)
    with pytest.raises(ValueError, match=rf"folds at theta = {found:.6g} deg"):
        curve.check(2 * found + 0.01)
    curve.check(2 * found * 0.99)
    # Up to the fold the inverse is exact (float64) and the largest radius is the fold's.
    theta = np.linspace(0.0, curve.max_angle() * 0.99, 400)
    np.testing.assert_allclose(curve.angle_np(curve.radius_np(theta)), theta, atol=1e-9)
    assert curve.max_radius() == pytest.approx(float(curve.radius_np(np.float64(curve.max_angle()))), rel=1e-12)
    with pytest.raises(ValueError, match="beyond the largest radius"):
        curve.angle(curve.max_radius() * 1.01)


def test_unified_polynomial_below_xi_1_reaches_the_domain_end():
    curve = dj.UnifiedPolynomial(0.6, 0.02, 0.001)
    assert curve.max_angle() == pytest.approx(math.acos(-0.6), rel=1e-12)
    # The inverse reaches just inside the end of the domain (cos θ + ξ = 1e-5), at radii far past any image.
    assert curve.max_plane_radius() > 7e4 and curve.max_radius() > curve.max_plane_radius()
    assert float(curve.angle_np(curve.max_radius())) == pytest.approx(math.acos(-0.6 + 1e-5), rel=1e-9)
    curve.check(250.0)  # 2 acos(−0.6) = 253.7°
    with pytest.raises(ValueError, match="unified lens' valid domain|outside the unified lens' domain|folds at"):
        curve.check(255.0)
    with pytest.raises(ValueError, match="outside the unified lens' domain"):
        curve.radius(2.3)  # cos(2.3) + 0.6 < 0


@pytest.mark.parametrize("curve", POLY_LENSES, ids=["kitti02", "unified-fold", "woodscape", "theta-fold"])
@pytest.mark.slow
def test_polynomial_families_jit_vmap_grad(curve):
    names = [f.name for f in dataclasses.fields(curve)]
    # A batch of two lenses (the lens and a slightly different one) through jit and vmap equals one by one.
    other = type(curve)(*(getattr(curve, n) * 1.01 for n in names))
    batch = type(curve)(*(jnp.asarray([getattr(curve, n), getattr(other, n)], jnp.float32) for n in names))
    radius = jnp.linspace(0.0, 0.9 * min(curve.max_radius(), other.max_radius(), 2.5), 11)
    mapped = np.asarray(jax.jit(jax.vmap(lambda c: c.angle(radius)))(batch))
    for row, one in zip(mapped, (curve, other), strict=True):
        np.testing.assert_allclose(row, one.angle_np(np.asarray(radius, np.float64)), rtol=3e-6, atol=3e-7)
    # dθ/dr and dθ/dp for every parameter p (one jitted gradient), against central differences of the float64 inverse.
    r0 = 0.6 * float(radius[-1])
    theta = float(curve.angle_np(np.float64(r0)))
    grads = jax.jit(jax.grad(lambda r, *p: type(curve)(*p).angle(r), argnums=tuple(range(len(names) + 1))))(
        jnp.float32(r0), *(jnp.float32(getattr(curve, n)) for n in names)
    )
    eps = 1e-6
    numeric = (curve.angle_np(np.float64(r0 + eps)) - curve.angle_np(np.float64(r0 - eps))) / (2 * eps)
    assert float(grads[0]) == pytest.approx(float(numeric), rel=1e-4)
    for n, grad in zip(names, grads[1:], strict=True):
        value = getattr(curve, n)
        h = 1e-5 * max(1.0, abs(value))
        hi = dataclasses.replace(curve, **{n: value + h}).angle_np(np.float64(r0))
        lo = dataclasses.replace(curve, **{n: value - h}).angle_np(np.float64(r0))
        assert float(grad) == pytest.approx(float((hi - lo) / (2 * h)), rel=2e-3, abs=1e-6), n
    # The forward curve differentiates too (plain jnp).
    slope = float(jax.grad(curve.radius)(jnp.float32(theta)))
    assert slope == pytest.approx(float(_slope(curve, np.float64(theta))), rel=1e-4)
    # Ring radii of the batch, jitted and mapped, as one lens at a time.
    rings = np.asarray(jax.jit(jax.vmap(lambda c: dj.ring_radii(c, fov_deg=190.0)))(batch))
    np.testing.assert_allclose(rings[0], dj.ring_radii(curve, fov_deg=190.0), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: dj.UnifiedPolynomial(-0.1).check(), "xi must be >= 0"),
        (lambda: dj.UnifiedPolynomial(0.5, float("nan")).radius(0.3), "k1 must be finite"),
        (lambda: dj.UnifiedPolynomial(0.5).radius(2.2), "outside the unified lens' domain"),
        (lambda: dj.ThetaPolynomial(np.ones(2), 0.0, 0.0).check(), "share one shape"),
        (lambda: dj.ThetaPolynomial.from_woodscape(0.0, 1.0, 0.0, 0.0), "k1 .* must be finite and > 0"),
        (lambda: dj.knn_table(dj.ThetaPolynomial(-0.3), fov_deg=200.0), "folds at theta = 95.493 deg"),
    ],
)
def test_bad_polynomial_lenses_raise(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_unstack_lenses_undoes_stack_lenses():
    singles = [lens.KannalaBrandt(0.01 * i, -0.002, 0.0, 0.001 * i) for i in range(3)]
    back = lens.unstack_lenses(lens.stack_lenses(singles))
    assert [type(x) for x in back] == [lens.KannalaBrandt] * 3
    for got, want in zip(back, singles, strict=True):
        np.testing.assert_allclose([got.k1, got.k2, got.k3, got.k4], [want.k1, want.k2, want.k3, want.k4], rtol=1e-6)
    assert lens.unstack_lenses(lens.Equidistant()) == [lens.Equidistant()]
