"""Procedural scenes: determinism, exact depth on analytic scenes, the on-disk cache, and the generator's
range."""

import numpy as np
import pytest

from darswin_jax.data import ProceduralSource, panorama_rays, render_panorama, scene_from_seed
from darswin_jax.data.procedural import Box, Material, Pillar, Scene, Sphere, render_rays

PLAIN = Material(color=(0.5, 0.5, 0.5), color2=(0.2, 0.2, 0.2))


def _empty_room(lo=(-1.5, -1.2, -2.0), hi=(2.5, 1.4, 3.0)):
    return Scene(lo=lo, hi=hi, faces=(PLAIN,) * 6, light=(0.0, 1.0, 0.0))


def test_deterministic_for_a_seed():
    a = render_panorama(scene_from_seed((3, 1)), 32)
    b = render_panorama(scene_from_seed((3, 1)), 32)
    c = render_panorama(scene_from_seed((3, 2)), 32)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])


def test_box_room_depth_is_exact():
    """Camera inside an empty box room: every hit point lies on a wall (one coordinate on the boundary, the
    others inside), and the distance is the smallest positive wall-plane distance (brute force over the 6
    planes)."""
    lo, hi = np.array([-1.5, -1.2, -2.0]), np.array([2.5, 1.4, 3.0])
    rays = panorama_rays(24, 48)
    _, depth = render_rays(_empty_room(tuple(lo), tuple(hi)), rays)
    p = depth[..., None] * rays
    on_wall = np.isclose(p, lo, atol=1e-5) | np.isclose(p, hi, atol=1e-5)
    assert np.all(on_wall.any(axis=-1))
    assert np.all((p >= lo - 1e-5) & (p <= hi + 1e-5))
    planes = []
    for axis in range(3):
        for bound in (lo[axis], hi[axis]):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = bound / rays[..., axis]
            planes.append(np.where(t > 0, t, np.inf))
    np.testing.assert_allclose(depth, np.min(planes, axis=0), rtol=2e-6)


def test_sphere_and_pillar_depth_is_exact():
    sph = Sphere(center=(1.0, 0.2, -2.0), radius=0.6, material=PLAIN)
    pil = Pillar(center_xz=(-1.0, 1.5), radius=0.3, material=PLAIN)
    scene = Scene(lo=(-4, -1.5, -4), hi=(4, 1.5, 4), faces=(PLAIN,) * 6, spheres=(sph,), pillars=(pil,))
    rays = panorama_rays(64, 128)
    _, depth = render_rays(scene, rays)
    p = depth[..., None] * rays
    on_sphere = np.isclose(np.linalg.norm(p - np.array(sph.center), axis=-1), sph.radius, atol=1e-5)
    on_pillar = np.isclose(np.hypot(p[..., 0] + 1.0, p[..., 2] - 1.5), pil.radius, atol=1e-5)
    # brute force: rays whose line passes within the radius of the sphere centre (in front) must hit it
    c = np.array(sph.center)
    along = rays @ c
    miss_dist = np.linalg.norm(c - along[..., None] * rays, axis=-1)
    expect_sphere = (along > 0) & (miss_dist < sph.radius - 1e-3)
    assert np.all(on_sphere[expect_sphere])
    assert on_sphere.sum() > 20 and on_pillar.sum() > 20
    t_exact = along - np.sqrt(np.maximum(sph.radius**2 - miss_dist**2, 0))
    np.testing.assert_allclose(depth[expect_sphere], t_exact[expect_sphere], rtol=1e-5)


def test_rotated_box_depth_is_exact():
    box = Box(center=(0.0, 0.0, -3.0), half=(0.5, 0.4, 0.3), yaw=0.6, material=PLAIN)
    scene = Scene(lo=(-6, -2, -6), hi=(6, 2, 6), faces=(PLAIN,) * 6, boxes=(box,))
    rays = panorama_rays(64, 128)
    _, depth = render_rays(scene, rays)
    p = depth[..., None] * rays - np.array(box.center)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    local = np.stack([c * p[..., 0] - s * p[..., 2], p[..., 1], s * p[..., 0] + c * p[..., 2]], axis=-1)
    on_box = np.all(np.abs(local) <= np.array(box.half) + 1e-5, axis=-1)
    assert on_box.sum() > 30
    # hit points on the box lie on one of its faces
    face = np.isclose(np.abs(local[on_box]), box.half, atol=1e-5).any(axis=-1)
    assert face.all()
    # the ray through the box centre: brute-force march along −z to the first point inside the rotated box
    _, d0 = render_rays(scene, np.array([[0.0, 0.0, -1.0]]))
    zs = np.linspace(-3.0, 0, 300001)
    inside = (np.abs(-s * (zs + 3.0)) <= 0.5) & (np.abs(c * (zs + 3.0)) <= 0.3)
    assert abs(float(d0[0]) - (-zs[inside].max())) < 2e-5


def test_generator_range_and_variety():
    depths = [render_panorama(scene_from_seed((0, i)), 32)[1] for i in range(12)]
    d = np.concatenate([x.ravel() for x in depths])
    assert d.min() > 0.05 and np.isfinite(d).all()
    assert np.mean(d > 8) > 0.001  # some rooms reach beyond the valid range
    medians = [np.median(x) for x in depths]
    assert max(medians) / min(medians) > 1.5  # rooms of varied size


@pytest.mark.parametrize("style,per_scene", [("classic", 2), ("random", 3)])  # random: a factors JSON too
def test_cache_written_once_and_reused(tmp_path, style, per_scene):
    src = ProceduralSource(6, height=16, style=style, cache=tmp_path, progress=False)
    assert src.generation_seconds > 0
    files = sorted(p.name for p in src.directory.iterdir())
    assert len(files) == 6 * per_scene
    again = ProceduralSource(8, height=16, style=style, cache=tmp_path, progress=False)
    rgb, depth = again.load(3)
    np.testing.assert_array_equal(np.asarray(depth), render_panorama(again.scene(3), 16)[1])
    assert rgb.dtype == np.uint8 and rgb.shape == (16, 32, 3)
    assert len(list(again.directory.iterdir())) == 8 * per_scene
    assert again.generate() == 0.0
    assert len(again.split_indices("test")) == 1 and len(again.split_indices("train")) == 7


@pytest.mark.parametrize("kwargs,match", [(dict(count=1), "count"), (dict(count=4, height=2), "height")])
def test_bad_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        ProceduralSource(cache=tmp_path, progress=False, **kwargs)
    with pytest.raises(ValueError, match="H x 2H"):
        render_panorama(scene_from_seed(0), 16, 20)
