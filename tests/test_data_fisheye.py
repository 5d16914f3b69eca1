"""Fisheye synthesis: the golden published warp, the closed-form lens, the mask rules, and an independent
check by ray casting a procedural scene straight through the lens."""

import math

import cv2
import numpy as np
import pytest

from darswin_jax import lens
from darswin_jax.data import (
    fisheye_from_panorama,
    fisheye_rays,
    panorama_rays,
    render_fisheye,
    render_panorama,
    scene_from_seed,
)
from darswin_jax.data.fisheye import _camera_rays, _directions_to_uv, fov_mask


@pytest.fixture(scope="module")
def warp(golden_dir):
    with np.load(golden_dir / "warp.npz") as z:
        return {k: z[k] for k in z.files}


def _golden_mask(g):
    d = g["fish_depth"]
    return g["valid"] & (d > 0) & (d <= 8)


def test_reference_mode_reproduces_golden_warp(warp):
    rgb, depth, mask = fisheye_from_panorama(
        warp["pano_rgb"],
        warp["pano_depth"],
        float(warp["xi"]),
        yaw_deg=float(warp["yaw_deg"]),
        size=64,
        render_size=64,
        reference=True,
    )
    gm = _golden_mask(warp)
    np.testing.assert_array_equal(mask, gm)
    np.testing.assert_allclose(rgb, warp["fish_rgb"], atol=2e-6)
    np.testing.assert_allclose(depth[gm], warp["fish_depth"][gm], rtol=2e-6)
    assert np.all(depth[~gm] == 0)


def test_reference_lookup_coordinates_match_golden(warp):
    rays, inside = _camera_rays(float(warp["xi"]), 175.0, 64, "table")
    u, v = _directions_to_uv(rays)
    valid = warp["valid"]
    np.testing.assert_array_equal(inside, valid)
    np.testing.assert_allclose(u[valid], warp["src_u"][valid], atol=1e-6)
    np.testing.assert_allclose(v[valid], warp["src_v"][valid], atol=1e-6)


def test_default_mode_against_golden(warp):
    """Default: one bilinear lookup with the yaw as a longitude shift (the reference resamples twice),
    closed-form inverse, nearest depth from the unrotated panorama. RGB agrees to the double-interpolation
    difference; every depth is a copy of the panorama pixel nearest to the golden lookup point (up to ties at
    the table-vs-closed-form θ)."""
    xi, yaw = float(warp["xi"]), float(warp["yaw_deg"])
    rgb, depth, mask = fisheye_from_panorama(
        warp["pano_rgb"], warp["pano_depth"], xi, yaw_deg=yaw, size=64, render_size=64
    )
    gm = _golden_mask(warp)
    np.testing.assert_array_equal(mask, gm)
    assert np.abs(rgb - warp["fish_rgb"]).max() < 5e-3
    assert np.abs(rgb - warp["fish_rgb"]).mean() < 5e-4
    h, w = warp["pano_depth"].shape
    row = np.clip(np.floor(warp["src_v"] * h - 0.5 + 0.5), 0, h - 1).astype(int)
    col = np.mod(np.floor((warp["src_u"] + yaw / 360) % 1 * w - 0.5 + 0.5), w).astype(int)
    expected = warp["pano_depth"][row, col]
    same = depth[gm] == expected[gm]
    assert same.mean() > 0.99


def test_closed_form_inverse_matches_lens_module():
    r = np.linspace(0, 3.0, 301)
    for xi in (0.0, 0.3, 0.6, 1.0):
        f = float(lens.focal_for_fov(xi, 175.0, 2.0))
        np.testing.assert_allclose(lens.unified_angle_np(r, xi, f), np.asarray(lens.unified_angle(r, xi, f)), atol=1e-6)


def test_rays_follow_the_lens():
    """Each ray's incidence angle from −z equals θ(r) of the lens (u = column, v = row on linspace(−1, 1)),
    the FOV circle is r <= 1, the right column looks to +x and the bottom row down."""
    xi, size = 0.4, 33
    rays, inside = fisheye_rays(xi, size=size)
    t = np.linspace(-1, 1, size)
    v, u = np.meshgrid(t, t, indexing="ij")
    r = np.hypot(u, v)
    theta = np.arccos(-rays[..., 2])
    f = float(lens.focal_for_fov(xi, 175.0, 2.0))
    np.testing.assert_allclose(theta[inside], np.asarray(lens.unified_angle(r[inside], xi, f)), atol=1e-6)
    np.testing.assert_array_equal(inside, r <= 1)
    assert rays[16, 32, 0] > 0.99 * math.sin(theta[16, 32])  # right column looks towards +x
    assert rays[32, 16, 1] < 0  # bottom row looks down
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)


def test_mask_rules():
    """0 outside the circle, invalid for depth 0, > 8 m, inf; a uniform 3 m sphere gives 3 m everywhere
    inside."""
    h = 32
    rgb = np.full((h, 2 * h, 3), 0.5, np.float32)
    depth = np.full((h, 2 * h), 3.0, np.float32)
    out_rgb, out_d, mask = fisheye_from_panorama(rgb, depth, 0.5, size=16, render_size=64)
    # depth comes from the render pixel under each output pixel's centre: 64-px pixel floor((j + 0.5) · 4),
    # whose position on the render's linspace(−1, 1, 64) decides inside / outside
    t = -1 + 2 * np.floor((np.arange(16) + 0.5) * 4) / 63
    inside = np.hypot(t[:, None], t[None, :]) <= 1
    np.testing.assert_array_equal(mask, inside)
    np.testing.assert_array_equal(fov_mask(16, 64), inside)
    np.testing.assert_array_equal(fov_mask(16, 16), fisheye_rays(0.5, size=16)[1])
    assert np.all(out_d[mask] == 3.0) and np.all(out_d[~mask] == 0)
    for bad in (0.0, 8.5, np.inf):
        depth2 = np.full((h, 2 * h), bad, np.float32)
        _, d2, m2 = fisheye_from_panorama(rgb, depth2, 0.5, size=16, render_size=16)
        assert not m2.any() and np.all(d2 == 0)
    _, d3, m3 = fisheye_from_panorama(rgb, np.full((h, 2 * h), 8.0, np.float32), 0.5, size=16, render_size=16)
    _, inside16 = fisheye_rays(0.5, size=16)
    assert m3.sum() == inside16.sum()  # exactly 8 m is valid
    assert np.all(out_rgb <= 0.5 + 1e-6) and np.all(out_rgb[~inside] < 0.5)  # black outside, blended at the rim


def test_nearest_pick_is_cv2_nearest_exact():
    size, render = 8, 64
    idx = np.minimum(np.floor((np.arange(size) + 0.5) * render / size).astype(int), render - 1)
    img = np.arange(render * render, dtype=np.float32).reshape(render, render)
    np.testing.assert_array_equal(
        cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST_EXACT), img[np.ix_(idx, idx)]
    )


def test_seam_is_continuous():
    """A panorama whose colour is a smooth periodic function of longitude: looking at the seam (yaw 180°)
    gives the same image as a panorama rolled by half a turn seen at yaw 0."""
    h = 64
    lon = (np.arange(2 * h) + 0.5) / (2 * h) * 2 * np.pi
    base = 0.5 + 0.4 * np.sin(lon)[None, :, None] * np.ones((h, 1, 3))
    depth = np.broadcast_to(2.0 + np.cos(lon)[None, :], (h, 2 * h)).astype(np.float32)
    a = fisheye_from_panorama(base.astype(np.float32), depth, 0.3, yaw_deg=180.0, size=32, render_size=64)
    rolled = np.roll(base, -h, axis=1).astype(np.float32)
    b = fisheye_from_panorama(rolled, np.roll(depth, -h, axis=1), 0.3, yaw_deg=0.0, size=32, render_size=64)
    np.testing.assert_allclose(a[0], b[0], atol=2e-3)  # cv2's 1/32-px weights
    np.testing.assert_array_equal(a[1], b[1])


def test_uint8_and_float_input_agree():
    rng = np.random.default_rng(0)
    rgb8 = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    depth = rng.uniform(1, 5, (32, 64)).astype(np.float32)
    a = fisheye_from_panorama(rgb8, depth, 0.7, yaw_deg=33, size=16, render_size=32)
    b = fisheye_from_panorama(rgb8.astype(np.float32) / 255, depth, 0.7, yaw_deg=33, size=16, render_size=32)
    np.testing.assert_allclose(a[0], b[0], atol=2.5 / 255)
    np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize("xi,yaw", [(0.0, 0.0), (0.6, 40.0), (1.0, 250.0)])
def test_warp_matches_direct_ray_casting(xi, yaw):
    """Independent check: a procedural scene rendered straight through the lens (no panorama) against the warp
    of its 256x512 panorama. Differences come only from the panorama's pixel grid (occlusion edges, texture
    edges)."""
    scene = scene_from_seed((7, 3))
    pano_rgb, pano_depth = render_panorama(scene, 256)
    d_rgb, d_depth, inside = render_fisheye(scene, xi, size=64, yaw_deg=yaw)
    w_rgb, w_depth, w_mask = fisheye_from_panorama(pano_rgb, pano_depth, xi, yaw_deg=yaw, size=64, render_size=64)
    both = w_mask & inside & (d_depth > 0) & (d_depth <= 8)
    assert both.sum() > 0.6 * inside.sum()
    rel = np.abs(w_depth[both] - d_depth[both]) / d_depth[both]
    assert np.median(rel) < 0.01
    assert np.mean(rel < 0.05) > 0.95
    err = np.abs(w_rgb - d_rgb)[inside]
    assert np.median(err) < 0.02 and err.mean() < 0.05
    # the mask follows the exact depth: pixels valid in one and not the other lie at the 8 m boundary or on
    # edges
    disagree = (w_mask != ((d_depth > 0) & (d_depth <= 8))) & inside
    assert disagree.mean() < 0.02


def test_pitch_and_roll():
    """Roll by 90° about the optical axis is an exact rot90 of the rays; pitch 90° looks straight up."""
    rays, _ = fisheye_rays(0.5, size=17)
    rolled, _ = fisheye_rays(0.5, size=17, roll_deg=90.0)
    up, _ = fisheye_rays(0.5, size=17, pitch_deg=90.0)
    np.testing.assert_allclose(up[8, 8], [0, 1, 0], atol=1e-12)
    # rotating the camera by +90° about its axis turns the image by 90°: compare as sets of rays per pixel
    assert np.allclose(np.rot90(rolled, 1, axes=(0, 1)), rays, atol=1e-9) or np.allclose(
        np.rot90(rolled, -1, axes=(0, 1)), rays, atol=1e-9
    )
    rgb = np.random.default_rng(1).random((32, 64, 3)).astype(np.float32)
    depth = np.full((32, 64), 2.0, np.float32)
    a = fisheye_from_panorama(rgb, depth, 0.5, pitch_deg=10.0, roll_deg=5.0, size=16, render_size=32)
    assert a[0].shape == (16, 16, 3)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(rgb=np.zeros((4, 8)), depth=np.zeros((4, 8))), "shape"),
        (dict(rgb=np.zeros((4, 6, 3)), depth=np.zeros((4, 6))), "2:1"),
        (dict(rgb=np.zeros((4, 8, 3)), depth=np.zeros((4, 7))), "depth must have shape"),
        (dict(rgb=np.full((4, 8, 3), 2.0), depth=np.ones((4, 8))), r"\[0, 1\]"),
        (dict(rgb=np.full((4, 8, 3), np.nan), depth=np.ones((4, 8))), "NaN"),
        (dict(rgb=np.zeros((4, 8, 3)), depth=np.full((4, 8), np.nan)), "NaN"),
        (dict(xi=-0.1), "xi"),
        (dict(xi=float("nan")), "finite"),
        (dict(size=1), "size"),
        (dict(size=64, render_size=32), "render_size"),
        (dict(fov_deg=200.0, xi=0.0), "field of view|domain"),
        (dict(reference=True, pitch_deg=3.0), "yaw only"),
    ],
)
def test_bad_input(kwargs, match):
    args = dict(rgb=np.zeros((4, 8, 3), np.float32), depth=np.ones((4, 8), np.float32), xi=0.5, size=4, render_size=8)
    args.update(kwargs)
    rgb, depth, xi = args.pop("rgb"), args.pop("depth"), args.pop("xi")
    with pytest.raises(ValueError, match=match):
        fisheye_from_panorama(rgb, depth, xi, **args)


@pytest.mark.parametrize("size", [7, 8, 64])
def test_fast_grid_matches_the_float64_rays(size):
    """The loader's float32 quadrant-mirrored lookup grid equals the direct float64 rays' (u, v)."""
    from darswin_jax.data.fisheye import _fast_uv

    for xi in (0.0, 0.55, 1.0):
        u, v, inside = _fast_uv(xi, 175.0, size, 0.0, 0.0)
        rays, inside64 = _camera_rays(xi, 175.0, size, "closed")
        u64, v64 = _directions_to_uv(rays)
        np.testing.assert_array_equal(inside, inside64)
        np.testing.assert_allclose(u, u64, atol=2e-6)
        np.testing.assert_allclose(v, v64, atol=2e-6)
        u_r, v_r, _ = _fast_uv(xi, 175.0, size, 1e-9, 0.0)  # the unmirrored path
        np.testing.assert_allclose(u_r, u64, atol=2e-6)
        np.testing.assert_allclose(v_r, v64, atol=2e-6)


def test_reference_resize_is_the_published_one(warp):
    """reference=True resizes like the published loader: depth by cv2 INTER_NEAREST (source pixel 8j, the
    0.44-px label offset), RGB by INTER_LINEAR (the mean of the 2 x 2 pixels around 8j + 3.5)."""
    args = (warp["pano_rgb"], warp["pano_depth"], 0.6)
    full_rgb, full_d, _ = fisheye_from_panorama(*args, yaw_deg=40.0, size=64, render_size=64, reference=True)
    small_rgb, small_d, _ = fisheye_from_panorama(*args, yaw_deg=40.0, size=8, render_size=64, reference=True)
    np.testing.assert_array_equal(small_d, full_d[::8, ::8])
    quad = full_rgb.reshape(8, 8, 8, 8, 3)[:, 3:5, :, 3:5].mean(axis=(1, 3))
    np.testing.assert_allclose(small_rgb, quad, atol=1e-5)
    # the default picks the centre pixel and averages the whole 8 x 8 block instead
    d_rgb, d_depth, _ = fisheye_from_panorama(*args, yaw_deg=40.0, size=8, render_size=64)
    f_rgb, f_depth, _ = fisheye_from_panorama(*args, yaw_deg=40.0, size=64, render_size=64)
    np.testing.assert_array_equal(d_depth, f_depth[4::8, 4::8])
    np.testing.assert_allclose(d_rgb, f_rgb.reshape(8, 8, 8, 8, 3).mean(axis=(1, 3)), atol=1e-5)


def _direction_field(d):
    """A smooth colour and depth as functions of the direction alone (an analytic 'panorama')."""
    rgb = 0.5 + 0.4 * np.stack([d[..., 0], d[..., 1] * d[..., 2], np.sin(2 * d[..., 2] + d[..., 0])], axis=-1)
    depth = 2.0 + d[..., 0] + 0.5 * d[..., 1] ** 2
    return rgb.astype(np.float32), depth.astype(np.float32)


@pytest.mark.parametrize("xi,yaw,pitch,roll", [(0.0, 0.0, 0.0, 0.0), (0.6, 123.0, 0.0, 0.0), (1.0, 300.0, 15.0, -30.0)])
def test_warp_of_an_analytic_panorama(xi, yaw, pitch, roll):
    """Panorama pixels hold a smooth function of their direction; the fisheye must hold the same function of
    each pixel's lens ray (closed form, fisheye_rays). Bilinear RGB is then accurate to the panorama's
    second-order error, nearest depth to half a panorama pixel."""
    h = 256
    pano_rgb, pano_depth = _direction_field(panorama_rays(h, 2 * h))
    rgb, depth, mask = fisheye_from_panorama(
        pano_rgb, pano_depth, xi, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, size=48, render_size=48
    )
    rays, inside = fisheye_rays(xi, size=48, yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll)
    exp_rgb, exp_depth = _direction_field(rays)
    np.testing.assert_array_equal(mask, inside)
    assert np.abs(rgb - exp_rgb)[inside].max() < 5e-3
    # nearest: within the depth change over half a panorama pixel diagonal (|grad| <= ~1.2 m/rad)
    assert np.abs(depth - exp_depth)[inside].max() < 1.2 * np.pi / h
    assert np.all(depth[~inside] == 0)


def test_positive_yaw_turns_the_camera_towards_plus_x():
    h = 64
    pano_rgb, pano_depth = _direction_field(panorama_rays(h, 2 * h))
    _, depth, _ = fisheye_from_panorama(pano_rgb, pano_depth, 0.5, yaw_deg=90.0, size=33, render_size=33)
    assert abs(depth[16, 16] - 3.0) < 0.05  # depth 2 + x with the centre ray along +x
