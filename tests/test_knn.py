"""k-NN tables (darswin_jax.knn): golden tables, brute force over the polar grid, jit/vmap, unprojection."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import knn, sampling

TAGS = {"xi0p000": 0.0, "xi0p500": 0.5, "xi1p000": 1.0}
RNG_XIS = tuple(float(x) for x in np.random.default_rng(20250).uniform(0.0, 1.0, 3))


@functools.cache
def _table_fn(**options):
    """One jitted knn_table per static configuration (ξ traced), so each configuration compiles once."""
    return jax.jit(lambda xi: knn.knn_table(xi, return_distances=True, **options))


_first_pass = jax.jit(knn._first_pass, static_argnums=(3, 4))


def _reference_d2(grid: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """Sorted squared distances (P, k) of the k nearest grid points, float64: cKDTree, or numpy in chunks."""
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # pragma: no cover - scipy is in the test extra
        cKDTree = None
    if cKDTree is not None and len(grid) > 20_000:
        d, _ = cKDTree(grid).query(points, k)
        return np.asarray(d).reshape(len(points), k) ** 2
    out = []
    for chunk in np.array_split(points, max(1, len(points) // 256)):
        d2 = ((chunk[:, None, :] - grid[None, :, :]) ** 2).sum(-1)
        out.append(np.sort(np.partition(d2, k - 1, axis=1)[:, :k], axis=1))
    return np.concatenate(out)


def _assert_exact(table, grid_f32: np.ndarray, image_size: int, k: int) -> None:
    """table (P, k) holds, per pixel, k distinct samples whose distances are the k smallest, ascending."""
    table = np.asarray(table)
    grid = np.asarray(grid_f32, np.float64).reshape(-1, 2)
    points = knn.pixel_offsets(image_size).astype(np.float64)
    assert table.shape == (image_size**2, k) and table.dtype == np.int32
    assert table.min() >= 0 and table.max() < len(grid)
    assert (np.diff(np.sort(table, axis=1), axis=1) > 0).all(), "a sample is listed twice for one pixel"
    ours = np.sqrt(((grid[table] - points[:, None, :]) ** 2).sum(-1))
    ref = np.sqrt(_reference_d2(grid, points, k))
    # Exact up to the float32 rounding of the sample positions (~1 ulp of 32 px; XLA may fuse r·cos φ into
    # the subtraction and use the unrounded product): the chosen distances are the k smallest ones.
    tol = 5e-6 + 1e-6 * ref
    assert (np.diff(ours, axis=1) >= -2 * tol[:, 1:]).all(), "neighbours not in ascending distance"
    np.testing.assert_array_less(np.abs(np.sort(ours, axis=1) - ref), tol)


# ------------------------------------------------------------------------------------------------------------
# Golden tables of the published code


@pytest.mark.parametrize("tag", sorted(TAGS))
def test_golden_tables(golden_dir, tag):
    golden = np.load(golden_dir / "knn.npz")
    idx, d2 = _table_fn()(jnp.float32(TAGS[tag]))
    idx, d2 = np.asarray(idx), np.asarray(d2)
    g_idx, g_d2 = golden[f"idx_{tag}"], golden[f"d2_{tag}"]
    assert idx.shape == g_idx.shape == (4096, 4) and idx.dtype == np.int32
    np.testing.assert_allclose(d2, g_d2, rtol=0, atol=1e-6)
    # Ties (README): an index not in the golden set must sit at the golden 4th distance.
    for p in np.nonzero((np.sort(idx, 1) != np.sort(g_idx, 1)).any(1))[0]:
        for j in set(idx[p]) - set(g_idx[p]):
            assert abs(d2[p, list(idx[p]).index(j)] - g_d2[p, -1]) <= 1e-6, (p, j)


@pytest.mark.slow
def test_golden_model_tables(golden_dir):
    """The tables the golden model ran with (ξ = 0.3, 0.8)."""
    golden = np.load(golden_dir / "model_small.npz")
    xis = golden["dist"][:, 0]
    idx, d2 = jax.vmap(_table_fn())(jnp.asarray(xis, jnp.float32))
    np.testing.assert_allclose(np.asarray(d2), golden["cl_d2"], rtol=0, atol=1e-6)
    same = (np.sort(np.asarray(idx), -1) == np.sort(golden["cl"], -1)).all(-1)
    assert same.mean() > 0.99


def test_distances_are_normalised(golden_dir):
    """d2 is in the published normalised units (px / 32)² and matches the tabled samples of the grid."""
    idx, d2 = _table_fn()(jnp.float32(0.5))
    grid = np.asarray(sampling.polar_grid(0.5), np.float64).reshape(-1, 2) / 32
    pix = knn.pixel_offsets(64) / 32
    np.testing.assert_allclose(((grid[np.asarray(idx)] - pix[:, None]) ** 2).sum(-1), d2, atol=1e-6)


# ------------------------------------------------------------------------------------------------------------
# Exactness against brute force


@pytest.mark.slow
@pytest.mark.parametrize("spacing", ["g", "theta", "tan"])
def test_brute_force_random_xi(spacing):
    fn = _table_fn(spacing=spacing)
    for xi in RNG_XIS + (0.0, 1.0):
        idx, _ = fn(jnp.float32(xi))
        _assert_exact(idx, sampling.polar_grid(jnp.float32(xi), spacing=spacing), 64, 4)


@pytest.mark.slow
@pytest.mark.parametrize(
    "options",
    [
        dict(image_size=32, radius_cuts=8, samples_per_patch=(5, 2)),
        dict(image_size=33, radius_cuts=8, samples_per_patch=(5, 2), spacing="tan"),  # odd: a pixel at ρ = 0
        dict(image_size=16, radius_cuts=2, azimuth_cuts=1, samples_per_patch=(3, 3), k=5),  # 3 azimuths < k
        dict(k=1),
        dict(k=3),  # not a power of two: top_k instead of the merge network
        dict(k=2),
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()),
)
def test_brute_force_other_grids(options):
    options = dict(options)
    k = options.pop("k", 4)
    size = options.get("image_size", 64)
    grid_options = {key: v for key, v in options.items() if key != "image_size"}
    for xi in (0.15, 0.85):
        idx, _ = _table_fn(k=k, **options)(jnp.float32(xi))
        _assert_exact(idx, sampling.polar_grid(jnp.float32(xi), image_size=size, **grid_options), size, k)


@pytest.mark.parametrize("spacing, xi", [("g", 0.9), ("tan", 0.6)])
@pytest.mark.slow
def test_fallback_is_exact(spacing, xi):
    """With no inner rings in the first pass the certificate fails for many pixels; the all-ring fallback
    must still return the exact neighbours."""
    radii = sampling.ring_radii(jnp.float32(xi), spacing=spacing)
    cos_sin = jnp.asarray(knn.azimuth_table(256))
    points = jnp.asarray(knn.pixel_offsets(64))
    *_, certified = _first_pass(radii, cos_sin, points, 4, 0)
    assert (~np.asarray(certified)).sum() > 100
    _, idx = jax.jit(functools.partial(knn.knn_search, k=4, inner_rings=0))(radii, cos_sin, points)
    _assert_exact(idx, sampling.polar_grid(jnp.float32(xi), spacing=spacing), 64, 4)


def test_first_pass_certifies_the_published_grid():
    """The fast path: the window alone is certified for every pixel (the fallback loop runs zero times)."""
    cos_sin = jnp.asarray(knn.azimuth_table(256))
    points = jnp.asarray(knn.pixel_offsets(64))
    for xi in (0.0, 0.5, 1.0):
        radii = sampling.ring_radii(jnp.float32(xi))
        *_, certified = _first_pass(radii, cos_sin, points, 4, knn._INNER_RINGS)
        assert np.asarray(certified).all()


def test_samples_match_polar_grid():
    """The search forms its samples as polar_grid does (radius times the float32 azimuth table)."""
    for spacing in ("g", "tan"):
        radii = sampling.ring_radii(jnp.float32(0.4), spacing=spacing)
        grid = sampling.polar_grid(jnp.float32(0.4), spacing=spacing)
        manual = np.asarray(radii)[:, None, None] * knn.azimuth_table(256)[None]
        np.testing.assert_array_equal(np.asarray(grid), manual)


# ------------------------------------------------------------------------------------------------------------
# jit, vmap, errors


@pytest.mark.slow
def test_plain_jit_vmap_agree():
    xis = (0.0, 0.37, 1.0)
    plain = np.stack([np.asarray(knn.knn_table(xi)) for xi in xis])  # eager (jitted inside per configuration)
    jitted = np.stack([np.asarray(_table_fn()(jnp.float32(xi))[0]) for xi in xis])
    mapped = np.asarray(jax.jit(jax.vmap(knn.knn_table))(jnp.asarray(xis, jnp.float32)))
    assert mapped.shape == (3, 4096, 4) and mapped.dtype == np.int32
    np.testing.assert_array_equal(np.sort(plain, -1), np.sort(jitted, -1))
    np.testing.assert_array_equal(np.sort(plain, -1), np.sort(mapped, -1))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(lens=np.zeros(2)), "one lens, got a batch"),
        (dict(lens=0.5, k=0), "k must"),
        (dict(lens=0.5, k=2.0), "k must"),
        (dict(lens=0.5, image_size=0), "image_size"),
        (dict(lens=-0.1), "xi"),
        (dict(lens=0.5, radius_cuts=0), "radius_cuts"),
        (dict(lens=0.5, samples_per_patch=(25,)), "samples_per_patch"),
        (dict(lens=0.5, spacing="cubic"), "spacing"),
        (dict(lens=0.0, fov_deg=190.0), "field of view"),
        (dict(lens=0.5, k=10, radius_cuts=1, azimuth_cuts=1, samples_per_patch=(2, 2)), "exceeds"),
    ],
)
def test_knn_table_errors(kwargs, match):
    kwargs = dict(kwargs)
    lens = kwargs.pop("lens")
    with pytest.raises(ValueError, match=match):
        knn.knn_table(lens, **kwargs)


def test_knn_search_errors():
    radii, cs, pts = jnp.zeros(4), jnp.zeros((8, 2)), jnp.zeros((5, 2))
    with pytest.raises(ValueError, match="radii"):
        knn.knn_search(jnp.zeros((4, 1)), cs, pts)
    with pytest.raises(ValueError, match="points"):
        knn.knn_search(radii, cs, jnp.zeros((5, 3)))
    with pytest.raises(ValueError, match="exceeds"):
        knn.knn_search(radii, cs, pts, k=33)


# ------------------------------------------------------------------------------------------------------------
# Unprojection


def _tables(rng, batch, num_samples, pixels, k):
    return jnp.asarray(rng.integers(0, num_samples, (batch, pixels, k)), jnp.int32)


def test_unproject_mean_and_vmap():
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(3, 500, 6)).astype(np.float32)
    tables = _tables(rng, 3, 500, 40, 4)
    out = jax.jit(jax.vmap(knn.unproject))(jnp.asarray(feats), tables)
    expected = np.stack([feats[b][np.asarray(tables[b])].mean(1) for b in range(3)])
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(knn.unproject(feats[1], tables[1])), expected[1], rtol=1e-6, atol=1e-6)


def test_unproject_gradient():
    """Linear in the features: the VJP is the scatter-add of cotangent / k; checked also by finite differences."""
    rng = np.random.default_rng(1)
    feats = jnp.asarray(rng.normal(size=(60, 3)).astype(np.float32))
    table = _tables(rng, 1, 60, 25, 4)[0]
    cot = rng.normal(size=(25, 3)).astype(np.float32)
    _, vjp = jax.vjp(lambda f: knn.unproject(f, table), feats)
    (grad,) = vjp(jnp.asarray(cot))
    expected = np.zeros((60, 3), np.float64)
    np.add.at(expected, np.asarray(table), cot[:, None, :] / 4)
    np.testing.assert_allclose(np.asarray(grad), expected, rtol=1e-5, atol=1e-6)

    def loss(f):
        return float(jnp.sum(knn.unproject(f, table) * cot))

    eps = 1e-2
    for n, c in [(int(table[0, 0]), 0), (int(table[7, 2]), 2)]:
        bump = jnp.zeros_like(feats).at[n, c].set(eps)
        fd = (loss(feats + bump) - loss(feats - bump)) / (2 * eps)
        assert abs(fd - float(grad[n, c])) < 1e-3


@pytest.mark.slow
def test_unproject_of_knn_table():
    """End to end: unprojecting the sample coordinates gives each pixel the mean of its neighbours' positions,
    within a pixel of the pixel itself inside the fisheye circle."""
    grid = sampling.polar_grid(jnp.float32(0.5)).reshape(-1, 2)
    out = np.asarray(knn.unproject(grid, knn.knn_table(0.5)))
    pts = knn.pixel_offsets(64)
    inside = np.hypot(pts[:, 0], pts[:, 1]) < 31.0
    assert np.abs(out - pts)[inside].max() < 0.5


@pytest.mark.parametrize(
    "features, table, match",
    [
        (np.zeros(10, np.float32), np.zeros((4, 4), np.int32), "features"),
        (np.zeros((10, 2), np.float32), np.zeros(4, np.int32), "table"),
        (np.zeros((10, 2), np.float32), np.zeros((4, 4), np.float32), "integer"),
    ],
)
def test_unproject_errors(features, table, match):
    with pytest.raises(ValueError, match=match):
        knn.unproject(features, table)


# ------------------------------------------------------------------------------------------------------------
# Host (numpy) version


@pytest.mark.parametrize("spacing, xi", [("g", 0.3), ("tan", 0.8)])
def test_host_version_is_exact(spacing, xi):
    idx = knn.knn_table_host(xi, spacing=spacing)
    assert isinstance(idx, np.ndarray)
    _assert_exact(idx, sampling.polar_grid(jnp.float32(xi), spacing=spacing), 64, 4)
    # Its fallback (every pixel uncertified without inner rings) is exact too.
    radii = np.asarray(sampling.ring_radii(jnp.float32(xi), spacing=spacing))
    _, idx0 = knn.knn_search_host(radii, knn.azimuth_table(256), knn.pixel_offsets(64), inner_rings=0)
    _assert_exact(idx0, sampling.polar_grid(jnp.float32(xi), spacing=spacing), 64, 4)


def test_host_matches_jax(golden_dir):
    golden = np.load(golden_dir / "knn.npz")
    idx, d2 = knn.knn_table_host(0.5, return_distances=True)
    np.testing.assert_allclose(d2, golden["d2_xi0p500"], rtol=0, atol=1e-6)
    same = (np.sort(idx, 1) == np.sort(np.asarray(knn.knn_table(0.5)), 1)).all(1)
    assert same.mean() > 0.99


@pytest.mark.parametrize("fn", [knn.knn_table, knn.knn_table_host])
def test_table_argument_errors_are_the_same_on_host_and_device(fn):
    with pytest.raises(ValueError, match="k must be a positive integer"):
        fn(0.5, k=0)
    with pytest.raises(ValueError, match="image_size must be a positive integer"):
        fn(0.5, image_size=0)
    with pytest.raises(ValueError, match="takes one lens, got a batch of shape"):
        fn(np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="xi must be >= 0"):
        fn(-0.3)


# ---------------------------------------------------------------------------------------------------------------
# The polar-cell table (ModelConfig.unproject="cell")


@pytest.mark.parametrize("xi", [0.0, 0.37, 1.0])
def test_cell_table_brackets_every_pixel_by_brute_force(xi):
    size = 64
    table = np.asarray(knn.cell_table(xi, image_size=size))
    grid = np.asarray(sampling.polar_grid(xi, image_size=size), np.float64)  # (400, 256, 2)
    radii = np.hypot(grid[:, 0, 0], grid[:, 0, 1])
    num_az = grid.shape[1]
    off = knn.pixel_offsets(size).astype(np.float64) * size / (size - 1)
    r, phi = np.hypot(off[:, 0], off[:, 1]), np.mod(np.arctan2(off[:, 1], off[:, 0]), 2 * np.pi)
    for p in np.random.default_rng(0).choice(size * size, 400, replace=False):
        # brute force: the last ring at or below the pixel's radius, the last azimuth at or below its angle
        i0 = min(int(np.flatnonzero(radii <= r[p] + 1e-4)[-1]), len(radii) - 2)
        j0 = int(np.floor(phi[p] / (2 * np.pi / num_az))) % num_az
        want = {i * num_az + j % num_az for i in (i0, i0 + 1) for j in (j0, j0 + 1)}
        got = set(table[p].tolist())
        if got != want:  # only a pixel on a ring radius (to float32 rounding) may pick the ring above instead
            assert abs(r[p] - radii[i0 + 1]) < 1e-3 or abs(r[p] - radii[i0]) < 1e-3, (p, got, want)
    # Same-ray invariance of the ring part: a pixel's ring pair follows its radius through the ring radii alone.
    assert table.dtype == np.int32 and table.shape == (size * size, 4)


def test_cell_table_jit_vmap_and_errors():
    xis = jnp.asarray([0.0, 0.5, 1.0], jnp.float32)
    batched = jax.jit(jax.vmap(knn.cell_table))(xis)
    for i, x in enumerate((0.0, 0.5, 1.0)):
        np.testing.assert_array_equal(batched[i], knn.cell_table(x))
    with pytest.raises(ValueError, match="one lens"):
        knn.cell_table(xis)
    with pytest.raises(ValueError):
        knn.cell_table(-0.1)
