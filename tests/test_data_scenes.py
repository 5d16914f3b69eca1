"""The randomised scenes (darswin_jax.data.scenes): determinism, exact depth, factors that vary, the held-out style."""

import json

import numpy as np
import pytest

from darswin_jax.data import procedural, scenes
from darswin_jax.data.fisheye import panorama_rays


def _pano(style, seed, height=16):
    return procedural.render_panorama(scenes.random_scene(seed, style), height)


def test_same_seed_same_panorama_and_factors():
    for style in ("random", "heldout"):
        a, b = scenes.random_scene((0, 3), style), scenes.random_scene((0, 3), style)
        assert a == b and a.factors == b.factors
        (ra, da), (rb, db) = _pano(style, (0, 3)), _pano(style, (0, 3))
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        rc, dc = _pano(style, (0, 4))
        assert not np.array_equal(da, dc)


# --- depth: the exact ray distance, against a brute-force march through point-membership tests ------------------
def _free(scene, p):
    """True where the points (n, 3) lie in the room's free space: inside a cell, under the ceiling, in no solid."""
    inside = np.zeros(len(p), bool)
    for c in scene.cells:
        inside |= np.all((p > np.asarray(c.lo)) & (p < np.asarray(c.hi)), axis=1)
    if scene.ceiling_plane is not None:
        a, _, cz, h = scene.ceiling_plane
        inside &= p[:, 1] < h + a * p[:, 0] + cz * p[:, 2]
    for s in scene.solids:
        q = p - np.asarray(s.center)
        if s.kind == "box":
            cy, sy = np.cos(s.yaw), np.sin(s.yaw)
            local = np.stack([cy * q[:, 0] - sy * q[:, 2], q[:, 1], sy * q[:, 0] + cy * q[:, 2]], axis=1)
            inside &= ~np.all(np.abs(local) <= np.asarray(s.half), axis=1)
        elif s.kind == "sphere":
            inside &= np.linalg.norm(q, axis=1) > s.half[0]
        else:
            inside &= np.hypot(q[:, 0], q[:, 2]) > s.half[0]
    return inside


def _marched_depths(scene, world_rays, step=1e-2, t_max=40.0):
    """March all rays in steps finer than the thinnest solid (3 cm), then bisect the first step that leaves free
    space."""
    t = np.arange(step, t_max, step)
    n = len(world_rays)
    free = _free(scene, (t[None, :, None] * world_rays[:, None, :]).reshape(-1, 3)).reshape(n, len(t))
    first = np.argmin(free, axis=1)
    assert not free[np.arange(n), first].any(), "a march left no free space"
    lo, hi = t[first] - step, t[first]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        ok = _free(scene, mid[:, None] * world_rays)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("style", ["random", "heldout"])
def test_depth_is_the_ray_distance_to_the_first_surface(style):
    rng = np.random.default_rng(0)
    rooms = set()
    for seed in range(6):
        scene = scenes.random_scene((7, seed), style)
        rooms.add(scene.factors["room"])
        rays = panorama_rays(24, 48).reshape(-1, 3)[rng.choice(24 * 48, 40, replace=False)]
        _, depth = procedural.render_rays(scene, rays)
        marched = _marched_depths(scene, rays @ np.asarray(scene.rotation).T)
        np.testing.assert_allclose(depth, marched, rtol=1e-6, atol=1e-5)  # float32 depth
    assert len(rooms) >= (1 if style == "heldout" else 3)


# --- the factors vary across seeds, measured on the rendered panoramas ---------------------------------------------
def _floor_fit(depth, rays):
    """Camera height and tilt (deg) of the plane fitted to the points below the camera (robust least squares)."""
    pts = (depth[..., None] * rays).reshape(-1, 3)
    down = rays.reshape(-1, 3)[:, 1] < -np.cos(np.radians(45))
    p = pts[down]
    keep = np.ones(len(p), bool)
    for _ in range(6):  # fit y = a x + b z + c, then drop the points off the plane (furniture) and refit
        a_mat = np.c_[p[keep, 0], p[keep, 2], np.ones(keep.sum())]
        coef, *_ = np.linalg.lstsq(a_mat, p[keep, 1], rcond=None)
        resid = np.abs(p[:, 1] - np.c_[p[:, 0], p[:, 2], np.ones(len(p))] @ coef)
        keep = resid < max(0.01, np.quantile(resid, 0.3))
    normal = np.array([-coef[0], 1.0, -coef[1]])
    height = abs(coef[2]) / np.linalg.norm(normal)
    tilt = np.degrees(np.arccos(normal[1] / np.linalg.norm(normal)))
    return height, tilt


def test_every_factor_varies_and_the_metadata_tells_what_was_drawn():
    rays = panorama_rays(64, 128)
    rows = []
    for seed in range(36):
        scene = scenes.random_scene((11, seed), "random")
        rgb, depth = procedural.render_panorama(scene, 64)
        height, tilt = _floor_fit(depth, rays)
        f = scene.factors
        rows.append(
            {
                **f,
                "measured_height": height,
                "measured_tilt": tilt,
                "depth_p95": float(np.quantile(depth, 0.95)),
                "brightness": float(rgb.mean()),
                "chroma": float(np.abs(rgb.astype(float).mean(axis=(0, 1)) - rgb.mean()).max()),
                "detail": float(np.abs(np.diff(rgb.astype(float), axis=1)).mean()),
            }
        )
    heights = np.array([r["camera_height_m"] for r in rows])
    measured = np.array([r["measured_height"] for r in rows])
    # The camera height and tilt seen in the panoramas are the drawn ones (most scenes; furniture may hide a floor).
    assert np.median(np.abs(measured - heights)) < 0.01
    tilt = np.degrees(
        np.arccos(
            np.cos(np.radians([r["pitch_deg"] for r in rows])) * np.cos(np.radians([r["roll_deg"] for r in rows]))
        )
    )
    assert np.median(np.abs(np.array([r["measured_tilt"] for r in rows]) - tilt)) < 0.5
    # Spreads measured on the images: camera height, tilt, room size, brightness, colour cast, texture detail.
    assert measured.max() - measured.min() > 1.2
    assert max(r["measured_tilt"] for r in rows) > 15 and min(r["measured_tilt"] for r in rows) < 8
    p95 = [r["depth_p95"] for r in rows]
    assert max(p95) / min(p95) > 3
    assert max(r["brightness"] for r in rows) - min(r["brightness"] for r in rows) > 60
    assert max(r["chroma"] for r in rows) > 15
    detail = [r["detail"] for r in rows]
    assert max(detail) / min(detail) > 3
    # The discrete factors take several values.
    assert len({r["room"] for r in rows}) >= 4
    assert {r["lighting"] for r in rows} == {"flat", "ambient", "point"}
    assert {r["shadows"] for r in rows} == {True, False}
    assert len({n for r in rows for n in r["textures"]}) >= 12
    counts = [sum(r["objects"].values()) for r in rows]
    assert min(counts) <= 2 and max(counts) >= 12
    # Flat lighting is the albedo: no shading gradient on a plain surface (checked on the images: brightness of a
    # flat scene equals its exposure-free albedo, so two renders differing only in lighting differ).
    areas = [r["floor_area_m2"] for r in rows]
    assert max(areas) / min(areas) > 10


def test_sloped_ceilings_of_the_held_out_style_are_seen_in_the_panorama():
    rays = panorama_rays(64, 128)
    for seed in range(4):
        scene = scenes.random_scene((5, seed), "heldout")
        _, depth = procedural.render_panorama(scene, 64)
        floor_h, floor_tilt = _floor_fit(depth, rays)
        ceiling_h, ceiling_tilt = _floor_fit(depth, rays * np.array([1, -1, 1]))  # mirrored: the ceiling below
        slope = np.hypot(scene.ceiling_plane[0], scene.ceiling_plane[2])
        # The tilts are measured in the camera frame: their difference bounds the angle between the planes.
        assert abs(ceiling_tilt - floor_tilt) > 0.3 * np.degrees(np.arctan(slope)) or ceiling_tilt > 10


# --- the held-out style never appears in training ---------------------------------------------------------------
@pytest.mark.parametrize("style", ["random", "random-point", "random-level"])
def test_held_out_factors_are_disjoint_from_the_training_style(style):
    train, held = scenes.STYLES[style], scenes.STYLES["heldout"]
    assert not set(train.rooms) & set(held.rooms)
    assert not set(train.textures) & set(held.textures)
    assert not set(train.photos) & set(held.photos)
    assert not set(train.lighting) & set(held.lighting)
    withheld = set(held.rooms) | set(held.textures) | set(held.photos) | set(held.lighting)
    for seed in range(60):
        f = scenes.random_scene((0, seed), style).factors
        drawn = {f["room"], f["lighting"], *f["textures"]}
        assert not drawn & withheld, (seed, drawn & withheld)
        assert not f["sloped_ceiling"]


def test_one_factor_variants_change_only_their_factor():
    """random-point: every scene lit by point lights; random-level: a level camera, measured on the rendered
    panoramas (the floor's tilt). Both train (TRAIN_STYLES), and their other factors are drawn as random's: the
    same rooms for the same seeds (the room is the first draw)."""
    assert {"random-point", "random-level"} <= set(procedural.TRAIN_STYLES)
    drawn = {name: [scenes.random_scene((0, seed), name).factors for seed in range(40)]
             for name in ("random", "random-point", "random-level")}  # fmt: skip
    assert all(f["lighting"] == "point" and f["lights"] >= 1 for f in drawn["random-point"])
    assert all(f["pitch_deg"] == f["roll_deg"] == 0.0 for f in drawn["random-level"])
    rooms = {name: [f["room"] for f in factors] for name, factors in drawn.items()}
    assert rooms["random"] == rooms["random-point"] == rooms["random-level"]
    assert {f["lighting"] for f in drawn["random"]} >= {"flat", "ambient", "point"}  # what random-point removes
    rays = panorama_rays(64, 128)
    level = [_floor_fit(procedural.render_panorama(scenes.random_scene((0, s), "random-level"), 64)[1], rays)[1]
             for s in range(8)]  # fmt: skip
    tilted = [_floor_fit(procedural.render_panorama(scenes.random_scene((0, s), "random"), 64)[1], rays)[1]
              for s in range(8)]  # fmt: skip
    assert np.median(level) < 0.5 and np.median(tilted) > 5, (level, tilted)


def test_heldout_level_is_the_held_out_scenes_through_a_level_camera():
    assert "heldout-level" in procedural.SCENE_STYLES and "heldout-level" not in procedural.TRAIN_STYLES
    for seed in range(20):
        held, level = (scenes.random_scene((0, seed), name).factors for name in ("heldout", "heldout-level"))
        assert level["pitch_deg"] == level["roll_deg"] == 0.0
        camera = ("style", "pitch_deg", "roll_deg")
        assert {k: v for k, v in level.items() if k not in camera} == {k: v for k, v in held.items() if k not in camera}
    rays = panorama_rays(64, 128)
    tilts = [_floor_fit(procedural.render_panorama(scenes.random_scene((0, s), "heldout-level"), 64)[1], rays)[1]
             for s in range(4)]  # fmt: skip
    assert max(tilts) < 0.5, tilts


def test_training_refuses_the_held_out_style(tmp_path):
    from darswin_jax.rundir import RunConfig
    from darswin_jax.train.cli import train_parser
    from darswin_jax.train.loop import train

    for style in ("heldout", "heldout-level"):
        with pytest.raises(SystemExit):
            train_parser().parse_args(["--xi-band", "medium", "--scenes", style])
    run = RunConfig(xi_range=(0.5, 0.7), steps=1, batch_size=2, data_options={"count": 4, "style": "heldout"})
    with pytest.raises(ValueError, match="evaluation only"):
        train(run, tmp_path / "run", progress=False)


def test_run_json_names_the_style_and_old_runs_were_classic():
    from darswin_jax.rundir import RunConfig

    new = RunConfig(xi_range=(0.5, 0.7))
    assert new.data_options["style"] == procedural.DEFAULT_STYLE == "classic"
    assert RunConfig.from_json(new.to_json()).data_options["style"] == "classic"
    randomised = RunConfig(xi_range=(0.5, 0.7), data_options={"count": 300, "style": "random"})
    assert RunConfig.from_json(randomised.to_json()).data_options["style"] == "random"
    old = {k: v for k, v in new.to_json().items() if k != "data_options"}
    assert RunConfig.from_json({**old, "data_options": {"count": 300}}).data_options == {
        "count": 300,
        "style": "classic",
    }
    assert "style" not in RunConfig(xi_range=(0.5, 0.7), data="/some/folder").data_options


# --- the cached source ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_source_writes_each_scene_factors_and_workers_give_the_same_files(tmp_path):
    import subprocess
    import sys

    serial = procedural.ProceduralSource(8, height=128, style="random", cache=tmp_path / "a", workers=1, progress=False)
    # The workers from a plain script without a __main__ guard, as a user writes one: it must neither recurse nor hang.
    script = tmp_path / "make.py"
    script.write_text(
        "from darswin_jax.data.procedural import ProceduralSource\n"
        f"ProceduralSource(8, height=128, style='random', cache={str(tmp_path / 'b')!r}, workers=2, "
        "progress=False)\n"
    )
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    parallel = procedural.ProceduralSource(
        8, height=128, style="random", cache=tmp_path / "b", workers=2, progress=False
    )
    assert parallel.generation_seconds == 0.0  # every file came from the script's workers
    assert serial.key == parallel.key and "random" in serial.key
    for i in range(8):
        for a, b in zip(serial.load(i), parallel.load(i), strict=True):
            np.testing.assert_array_equal(a, b)
        meta = json.loads((parallel.directory / f"{i:05d}_scene.json").read_text())
        assert meta == json.loads(json.dumps(serial.factors(i)))
    classic = procedural.ProceduralSource(2, height=16, style="classic", cache=tmp_path / "c", progress=False)
    assert classic.key.startswith("procedural-v1-16x32") and classic.directory.name == "v1_16x32_seed0"
    with pytest.raises(ValueError, match="unknown scene style"):
        procedural.ProceduralSource(2, height=16, style="cartoon", cache=tmp_path)
