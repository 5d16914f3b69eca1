"""Bilinear gather (darswin_jax.gather): golden polar images, scipy, conventions, jit/vmap, gradients, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import gather, native, sampling

TAGS = {"xi0p000": 0.0, "xi0p500": 0.5, "xi1p000": 1.0}


def _scipy_bilinear(image: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Independent reference: scipy's order-1 spline with zero padding ('grid-constant'), in float64."""
    ndimage = pytest.importorskip("scipy.ndimage")
    flat = coords.reshape(-1, 2).T.astype(np.float64)
    out = [
        ndimage.map_coordinates(image[..., c].astype(np.float64), flat, order=1, mode="grid-constant", cval=0.0)
        for c in range(image.shape[-1])
    ]
    return np.stack(out, axis=-1).reshape(coords.shape[:-1] + (image.shape[-1],))


def _random_coords(rng, shape, height, width):
    """Coordinates inside, on the border, just outside and far outside the image, some on integers."""
    coords = np.stack([rng.uniform(-2.5, height + 1.5, shape), rng.uniform(-2.5, width + 1.5, shape)], axis=-1).astype(
        np.float32
    )
    flat = coords.reshape(-1, 2)
    flat[::7] = np.round(flat[::7])  # exact pixel centres and integer borders (-1, H)
    flat[1::11, 0] = -1.0
    flat[2::13, 1] = width - 1
    flat[3::17] = [1e9, -1e9]
    return coords


@pytest.mark.parametrize("impl", ["xla", "native"])
@pytest.mark.parametrize("tag", sorted(TAGS))
def test_golden_polar_images(golden_dir, tag, impl):
    if impl == "native" and not native.status().ok:
        pytest.skip(f"native kernel not available here: {native.status().reason}")
    golden = np.load(golden_dir / "gather.npz")
    polar = sampling.sample_polar(golden["image"], jnp.float32(TAGS[tag]), impl=impl)
    assert polar.shape == (400, 256, 3) and polar.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(polar), golden[f"polar_{tag}"], rtol=0, atol=1e-4)


def test_golden_grid_gather(golden_dir):
    """The gather alone, on the reference's own float32 grid: agrees to float32 rounding."""
    golden, rings = np.load(golden_dir / "gather.npz"), np.load(golden_dir / "rings.npz")
    for tag in TAGS:
        offsets = np.stack([rings[f"x_g_{tag}"], rings[f"y_g_{tag}"]], axis=-1)
        coords = (offsets / 32 + 1) / 2 * 63  # grid_sample's align-corners unnormalisation
        polar = gather.bilinear(golden["image"], jnp.asarray(coords, jnp.float32))
        np.testing.assert_allclose(np.asarray(polar), golden[f"polar_{tag}"], rtol=0, atol=2e-6)


@pytest.mark.parametrize("shape, channels", [((7, 9), 3), ((64, 64), 1), ((5, 4), 6)])
def test_matches_scipy(shape, channels):
    rng = np.random.default_rng(sum(shape) + channels)
    image = rng.uniform(-1, 1, shape + (channels,)).astype(np.float32)
    coords = _random_coords(rng, (37, 11), *shape)
    out = gather.bilinear(image, coords)
    assert out.shape == (37, 11, channels)
    np.testing.assert_allclose(np.asarray(out), _scipy_bilinear(image, coords), rtol=0, atol=2e-6)


@pytest.mark.slow
def test_conventions():
    image = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2) + 1.0
    at = lambda *rc: np.asarray(gather.bilinear(image, jnp.asarray(rc, jnp.float32)))  # noqa: E731
    np.testing.assert_array_equal(at(1.0, 2.0), image[1, 2])  # pixel centres are integers
    np.testing.assert_allclose(at(0.5, 0.5), image[:2, :2].mean((0, 1)))
    np.testing.assert_allclose(at(-0.5, 1.0), 0.5 * image[0, 1])  # half-way to the zero padding
    np.testing.assert_allclose(at(1.0, 2.25), 0.75 * image[1, 2])
    for outside in [(-1.0, 1.0), (2.0, 1.0), (0.0, 3.0), (1e30, 0.0), (np.inf, 1.0), (-np.inf, -np.inf)]:
        np.testing.assert_array_equal(at(*outside), 0.0)
    # Leading dimensions are kept; a single point gives (C,).
    assert gather.bilinear(image, jnp.zeros((2, 3, 4, 2))).shape == (2, 3, 4, 2)
    assert gather.bilinear(image, jnp.zeros(2)).shape == (2,)


@pytest.mark.slow
def test_jit_and_vmap():
    rng = np.random.default_rng(3)
    images = rng.uniform(size=(4, 16, 12, 3)).astype(np.float32)
    coords = _random_coords(rng, (4, 50), 16, 12)
    plain = np.stack([np.asarray(gather.bilinear(im, co)) for im, co in zip(images, coords, strict=True)])
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(gather.bilinear))(images, coords)), plain, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(gather.bilinear)(images[1], coords[1])), plain[1], atol=1e-6)
    # One image at many coordinate sets, and many images at one set.
    shared = np.asarray(jax.vmap(gather.bilinear, in_axes=(None, 0))(images[0], coords))
    np.testing.assert_allclose(shared[2], np.asarray(gather.bilinear(images[0], coords[2])), atol=1e-6)
    many = np.asarray(jax.vmap(gather.bilinear, in_axes=(0, None))(images, coords[0]))
    np.testing.assert_allclose(many[3], np.asarray(gather.bilinear(images[3], coords[0])), atol=1e-6)


def test_sample_polar_batched():
    rng = np.random.default_rng(4)
    images = jnp.asarray(rng.uniform(size=(3, 64, 64, 3)).astype(np.float32))
    xis = jnp.asarray([0.0, 0.4, 1.0], jnp.float32)
    polar = jax.jit(jax.vmap(sampling.sample_polar))(images, xis)
    grid = np.asarray(jax.vmap(sampling.polar_grid)(xis))
    for b in range(3):
        ref = _scipy_bilinear(np.asarray(images[b]), sampling.grid_to_pixels(grid[b]))
        np.testing.assert_allclose(np.asarray(polar[b]), ref, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_gradient_in_image():
    """Linear in the image: the VJP is the adjoint (dot-product test) and matches finite differences."""
    rng = np.random.default_rng(5)
    image = jnp.asarray(rng.uniform(size=(9, 8, 2)).astype(np.float32))
    coords = jnp.asarray(_random_coords(rng, (300,), 9, 8))
    out, vjp = jax.vjp(lambda im: gather.bilinear(im, coords), image)
    cot = jnp.asarray(rng.normal(size=out.shape).astype(np.float32))
    (grad,) = vjp(cot)
    other = jnp.asarray(rng.normal(size=image.shape).astype(np.float32))
    lhs = float(jnp.vdot(gather.bilinear(other, coords), cot))
    assert lhs == pytest.approx(float(jnp.vdot(other, grad)), rel=1e-4, abs=1e-4)
    loss = lambda im: float(jnp.vdot(gather.bilinear(im, coords), cot))  # noqa: E731
    eps = 0.25  # exact for a linear function up to rounding
    for r, c, ch in [(0, 0, 0), (4, 3, 1), (8, 7, 0)]:
        bump = jnp.zeros_like(image).at[r, c, ch].set(eps)
        fd = (loss(image + bump) - loss(image - bump)) / (2 * eps)
        assert fd == pytest.approx(float(grad[r, c, ch]), rel=1e-3, abs=1e-3)


@pytest.mark.slow
def test_gradient_in_coords():
    rng = np.random.default_rng(6)
    image = jnp.asarray(rng.uniform(size=(10, 10, 3)).astype(np.float32))
    coords = jnp.asarray(rng.uniform(0.1, 8.9, (20, 2)).astype(np.float32))
    coords = coords.at[:, 1].set(jnp.floor(coords[:, 1]) + 0.5)  # keep clear of the kinks at integers
    coords = coords.at[:, 0].set(jnp.floor(coords[:, 0]) + 0.3)
    grad = jax.grad(lambda co: gather.bilinear(image, co).sum())(coords)
    eps = 1e-2
    for axis in (0, 1):
        bump = jnp.zeros_like(coords).at[:, axis].set(eps)
        fd = (gather.bilinear(image, coords + bump).sum(-1) - gather.bilinear(image, coords - bump).sum(-1)) / (2 * eps)
        np.testing.assert_allclose(np.asarray(grad[:, axis]), np.asarray(fd), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize(
    "image, coords, match",
    [
        (np.zeros((4, 4)), np.zeros((3, 2)), "image must have shape"),
        (np.zeros((1, 4, 4, 3)), np.zeros((3, 2)), "image must have shape"),
        (np.zeros((4, 4, 3)), np.zeros((3, 3)), "coords must have shape"),
        (np.zeros((4, 4, 3)), np.zeros(()), "coords must have shape"),
        (np.zeros((4, 4, 3), np.int32), np.zeros((3, 2)), "floating-point"),
        (np.zeros((4, 4, 3)), np.zeros((3, 2), np.int32), "floating-point"),
        (np.zeros((0, 4, 3)), np.zeros((3, 2)), "empty"),
    ],
)
def test_errors(image, coords, match):
    with pytest.raises(ValueError, match=match):
        gather.bilinear(image, coords)
