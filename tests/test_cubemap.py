"""The partial cubemap (darswin_jax.cubemap) against the lens functions and the data generator's rays.

Tolerances: a fisheye pixel's ray and the ray of its cubemap point agree to 1e-5 rad (float32 geometry; measured
<= 2e-6 rad, the worst at ξ = 0 near the rim), and the round trip fisheye → cubemap → fisheye returns the pixel to
1e-3 px (measured <= 8e-5 px; at ξ = 0 the rim's radius moves ~730 px per rad of incidence angle).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import cubemap, lens
from darswin_jax.data.fisheye import fisheye_rays

FOV = lens.DEFAULT_FOV_DEG
LENSES = {
    "xi=0": 0.0,
    "xi=0.5": 0.5,
    "xi=1": 1.0,
    "kb": lens.KannalaBrandt(0.02, -0.01, 0.003, 0.0),
    "equisolid": lens.Equisolid(),
}
RAY_TOL_RAD = 1e-5
ROUND_TRIP_TOL_PX = 1e-3


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) between rays (..., 3), float64, accurate for small angles (atan2 of |a x b| and a.b)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _reference_plane(ray: np.ndarray, extent: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Independent float64 reference: the ray hits the cube face of its largest coordinate among (−z, |x|, |y|);
    the side faces unfold outwards from the front face's edges. → (a, b, clear): clear is False on a cube edge,
    where two faces see the ray (e.g. pixels on a diagonal), and float32 rounding may pick either."""
    x, y, z = ray[..., 0], ray[..., 1], ray[..., 2]
    m = np.stack([-z, np.abs(x), np.abs(y)], axis=-1)
    top2 = np.sort(m, axis=-1)[..., -2:]
    clear = top2[..., 1] - top2[..., 0] > 1e-5
    face = np.argmax(m, axis=-1)
    hit = ray / np.max(m, axis=-1, keepdims=True)  # the point on the face plane (largest coordinate 1)
    hx, hy, hz = hit[..., 0], hit[..., 1], hit[..., 2]
    a = np.select([face == 0, face == 1], [hx, np.sign(hx) * (2 + hz)], hx)
    b = np.select([face == 0, face == 1], [-hy, -hy], -np.sign(hy) * (2 + hz))
    assert np.all(np.abs(a) <= extent + 1e-9) and np.all(np.abs(b) <= extent + 1e-9)
    return a, b, clear


def _valid_pixels(seed: int, n: int = 500) -> tuple[np.ndarray, np.ndarray]:
    _, inside = fisheye_rays(0.0, size=64)
    rows, cols = np.nonzero(inside)
    pick = np.random.default_rng(seed).choice(len(rows), n, replace=False)
    return rows[pick], cols[pick]


@pytest.mark.slow
@pytest.mark.parametrize("name", LENSES)
def test_a_fisheye_pixel_and_its_cubemap_point_see_the_same_ray(name):
    curve = LENSES[name]
    rays, _ = fisheye_rays(curve, size=64)  # the data generator's rays (float64, its own code)
    rows, cols = _valid_pixels(seed=len(name))
    want = rays[rows, cols]
    ray = cubemap.fisheye_to_ray(rows.astype(np.float32), cols.astype(np.float32), curve)
    assert _angle(ray, want).max() < RAY_TOL_RAD
    a, b, face = cubemap.ray_to_plane(ray)
    ref_a, ref_b, clear = _reference_plane(want, cubemap.canvas_extent(FOV))
    assert clear.mean() > 0.9
    np.testing.assert_allclose(np.asarray(a)[clear], ref_a[clear], atol=2e-5)
    np.testing.assert_allclose(np.asarray(b)[clear], ref_b[clear], atol=2e-5)
    # Through the canvas pixel coordinates and back to a ray
    row, col = cubemap.plane_to_canvas(a, b)
    assert np.all((np.asarray(row) > -0.5) & (np.asarray(row) < 63.5) & (np.asarray(col) > -0.5))
    back = cubemap.plane_to_ray(*cubemap.canvas_to_plane(row, col))
    assert _angle(back, want).max() < RAY_TOL_RAD
    # Every face is a perspective image: the ray through the plane point is the face normal plus the in-plane offset.
    front = np.asarray(face) == cubemap.FRONT
    np.testing.assert_allclose(np.asarray(a)[front], (want[..., 0] / -want[..., 2])[front], rtol=1e-5, atol=1e-6)
    assert set(np.unique(face)) == {cubemap.FRONT, cubemap.SIDE_X, cubemap.SIDE_Y}


@pytest.mark.parametrize("name", LENSES)
def test_round_trip_fisheye_cubemap_fisheye_returns_the_pixel(name):
    curve = LENSES[name]
    rows, cols = _valid_pixels(seed=7)
    ray = cubemap.fisheye_to_ray(rows.astype(np.float32), cols.astype(np.float32), curve)
    row, col = cubemap.plane_to_canvas(*cubemap.ray_to_plane(ray)[:2])
    back_row, back_col = cubemap.ray_to_fisheye(cubemap.plane_to_ray(*cubemap.canvas_to_plane(row, col)), curve)
    assert np.hypot(np.asarray(back_row) - rows, np.asarray(back_col) - cols).max() < ROUND_TRIP_TOL_PX


def test_canvas_is_the_cross_of_five_faces_cropped_to_the_valid_area():
    extent = cubemap.canvas_extent(FOV)
    assert extent == pytest.approx(2 - 1 / math.tan(math.radians(87.5)))
    mask = cubemap.canvas_mask(64, FOV)
    # 64² minus the four 16 x 16 corners: at 175° every pixel of the cross sees the FOV
    assert mask.sum() == 64 * 64 - 4 * 16 * 16 and mask[32].all() and mask[:, 32].all() and not mask[0, 0]
    # The edge of the crop is the rim on the axes: the canvas' border point (A, 0) sees θ_max exactly.
    ray = np.asarray(cubemap.plane_to_ray(jnp.float32(extent), jnp.float32(0.0)))
    assert math.degrees(math.acos(-ray[2])) == pytest.approx(FOV / 2, abs=1e-4)
    with pytest.raises(ValueError, match="field of view in"):
        cubemap.canvas_extent(190.0)


@pytest.mark.slow
def test_reprojection_reads_only_valid_canvas_pixels_with_weights_summing_to_one():
    mask = cubemap.canvas_mask(64, FOV)
    canvas = np.where(mask, 1.0, 1000.0).astype(np.float32)[..., None]  # invalid pixels: a value that would show
    for curve in LENSES.values():
        out = np.asarray(cubemap.from_cubemap(jnp.asarray(canvas), curve))
        np.testing.assert_allclose(out, 1.0, atol=1e-5)


@pytest.mark.slow
def test_undistort_and_reproject_a_smooth_image_round_trip():
    # An image that is a smooth function of the ray: to the cubemap and back it stays the same inside the FOV.
    w = np.array([0.3, -0.5, 0.8])
    for curve in (0.5, 1.0, lens.KannalaBrandt(0.02, -0.01, 0.003, 0.0)):
        rays, inside = fisheye_rays(curve, size=64)
        image = jnp.asarray((rays @ w)[..., None], jnp.float32)
        canvas = cubemap.to_cubemap(image, curve)
        # The canvas holds the same function of its own rays
        t = jnp.arange(64, dtype=jnp.float32)
        canvas_rays = np.asarray(cubemap.plane_to_ray(*cubemap.canvas_to_plane(t[:, None], t[None, :])))
        mask = cubemap.canvas_mask()
        inner = mask & (-canvas_rays[..., 2] > math.cos(math.radians(80)))  # away from the rim's zero padding
        assert np.abs(np.asarray(canvas)[..., 0] - canvas_rays @ w)[inner].max() < 0.05
        back = np.asarray(cubemap.from_cubemap(canvas, curve))[..., 0]
        inner_fish = inside & (rays[..., 2] < -math.cos(math.radians(80)))
        err = np.abs(back - np.asarray(image)[..., 0])[inner_fish]
        assert err.max() < 0.05 and err.mean() < 0.01


@pytest.mark.slow
def test_jit_and_vmap_over_a_lens_batch_match_one_lens_at_a_time():
    image = jax.random.uniform(jax.random.key(0), (3, 64, 64, 2))
    xi = jnp.array([0.0, 0.45, 1.0])
    canvas = jax.jit(jax.vmap(lambda im, x: cubemap.to_cubemap(im, x)))(image, xi)
    back = jax.jit(jax.vmap(lambda c, x: cubemap.from_cubemap(c, x)))(canvas, xi)
    assert canvas.shape == (3, 64, 64, 2) and back.shape == (3, 64, 64, 2)
    for i in range(3):
        # jit's float rounding differs: at ξ = 0 the rim's coordinates move ~5e-5 px (730 px per rad), as do samples
        np.testing.assert_allclose(canvas[i], cubemap.to_cubemap(image[i], float(xi[i])), atol=2e-4)
        np.testing.assert_allclose(back[i], cubemap.from_cubemap(canvas[i], float(xi[i])), atol=2e-4)
    kb = lens.KannalaBrandt(jnp.array([0.0, 0.02]), jnp.array([0.0, -0.01]), jnp.zeros(2), jnp.zeros(2))
    coords = jax.jit(jax.vmap(lambda c: jnp.stack(cubemap.undistort_coords(c))))(kb)
    want = jnp.stack(cubemap.undistort_coords(lens.Equidistant()))
    valid = cubemap.canvas_mask()  # (the corners' rays are arbitrary: a diagonal corner pixel may take either side)
    np.testing.assert_allclose(np.asarray(coords[0])[:, valid], np.asarray(want)[:, valid], atol=1e-4)
