"""Fisheye folders from the built-in scenes (darswin_jax.data.fisheye_synth, `python -m darswin_jax.data
fisheye-folder`): the published calibrations written in their own formats, the rays each pixel holds, and the folder
read back through its camera."""

import json
import math
import re

import cv2
import numpy as np
import pytest
from test_camera import KITTI360, WOODSCAPE_FV, _mei_project, _woodscape_project

from darswin_jax.camera import read_calibration
from darswin_jax.data.__main__ import main as data_main
from darswin_jax.data.fisheye import panorama_lookup, panorama_rays
from darswin_jax.data.fisheye_folders import FisheyeFolderSource, read_folder_depth, view_rays
from darswin_jax.data.fisheye_synth import builtin_camera, camera_image, write_calibration, write_fisheye_folder
from darswin_jax.data.procedural import DEFAULT_STYLE, render_panorama, scene_of


@pytest.mark.parametrize("name", ["kitti360-02", "kitti360-03"])
def test_kitti360_calibration_written_as_published(name, tmp_path):
    camera, (fmt, fov, ext, scale) = builtin_camera(name)
    assert (fmt, fov, ext, scale) == ("mei", 185.0, ".png", 256.0)
    path = write_calibration(camera, tmp_path / "calib.yaml", fmt)
    text = path.read_text()
    assert text.startswith("%YAML:1.0\n---\nmodel_type: MEI\n")
    # The file's numbers, read by a regex here, are the dataset's values to the last digit printed.
    values = {k: float(v) for k, v in re.findall(r"^\s*(\w+): ([-+0-9.e]+)$", text, re.M)}
    published = KITTI360["image_" + name[-2:]]
    for key, value in published.items():
        assert values[key] == pytest.approx(value, rel=1e-15, abs=1e-18), key
    assert values["image_width"] == values["image_height"] == 1400
    assert read_calibration(path) == camera


def test_woodscape_calibration_written_as_published(tmp_path):
    camera, (fmt, *_) = builtin_camera("woodscape-fv")
    path = write_calibration(camera, tmp_path / "FV.json", fmt)
    written = json.loads(path.read_text())
    for key, value in WOODSCAPE_FV["intrinsic"].items():
        assert written["intrinsic"][key] == (value if isinstance(value, str) else pytest.approx(value, abs=1e-12)), key
    assert written["name"] == "FV" and read_calibration(path) == camera


def test_opencv_calibration_round_trips(tmp_path):
    camera, (fmt, *_) = builtin_camera("kb:0.0035,0.0007,-0.002,0.0002", image_size=(320, 240))
    camera = camera.resized((160, 128))  # unequal scales: fx != fy
    path = write_calibration(camera, tmp_path / "c.yaml", fmt)
    back = read_calibration(path)
    assert back.image_size == (160, 128) and back.lens == camera.lens
    assert back.focal_px == pytest.approx(camera.focal_px, rel=1e-12)
    assert back.scale_xy == pytest.approx(camera.scale_xy, rel=1e-12)
    assert back.centre_xy == pytest.approx(camera.centre_xy, rel=1e-12)
    with pytest.raises(ValueError, match="MEI holds a UnifiedPolynomial"):
        write_calibration(camera, tmp_path / "x.yaml", "mei")


def test_camera_image_rays_are_the_calibrations(tmp_path):
    """Each pixel's ray, projected by the formats' equations (tests/test_camera.py), is that pixel; its depth is an
    analytic panorama's at that ray."""
    h = 64
    dirs = panorama_rays(h, 2 * h)
    pano_depth = (3 + dirs[..., 0] + 0.5 * dirs[..., 1]).astype(np.float32)  # panorama frame: x right, y up
    pano_rgb = np.zeros((h, 2 * h, 3), np.uint8)
    for name, project, calib in (
        ("kitti360-02", _mei_project, KITTI360["image_02"]),
        ("woodscape-fv", _woodscape_project, WOODSCAPE_FV["intrinsic"]),
    ):
        camera, (_, fov, *_) = builtin_camera(name)
        camera = camera.resized(tuple(s // 10 for s in camera.image_size))
        rgb, depth, rays = camera_image(camera, pano_rgb, pano_depth, fov_deg=fov)
        ok = np.all(np.isfinite(rays), -1)
        assert ok.mean() > 0.6 and np.all(depth[~ok] == 0)
        w, hh = camera.image_size
        grid = np.stack(np.meshgrid(np.arange(w), np.arange(hh)), -1)[ok]
        # The calibration's equations at full size, then the resize (u + 0.5) · W'/W − 0.5 per axis.
        full = builtin_camera(name)[0].image_size
        uv = project(rays[ok], calib)
        uv = (uv + 0.5) * np.array([w / full[0], hh / full[1]]) - 0.5
        assert np.abs(uv - grid).max() < 1e-6
        theta = np.arccos(rays[ok][:, 2])
        assert theta.max() <= math.radians(fov) / 2 + 1e-12
        expected = 3 + rays[ok][:, 0] - 0.5 * rays[ok][:, 1]  # camera frame: y down
        assert np.abs(depth[ok] - expected).max() < 1.5 * math.pi / h  # the nearest panorama pixel


def test_fisheye_folder_command_writes_the_kitti_layout(tmp_path):
    out = tmp_path / "k"
    argv = ["fisheye-folder", "--camera", "kitti360-02", "--out", str(out), "--count", "3", "--scale", "0.1",
            "--panorama-height", "64", "--sparse", "0.25", "--no-progress"]  # fmt: skip
    assert data_main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["calib.yaml", "depth", "folder.json", "images"]
    assert json.loads((out / "folder.json").read_text()) == {"depth_scale": 256.0, "fov_deg": 185.0}
    raw = cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (140, 140)
    assert cv2.imread(str(out / "images" / "000000.png")).shape == (140, 140, 3)
    measured = read_folder_depth(out / "depth" / "000000.png", 256.0)
    seen = camera_image(read_calibration(out / "calib.yaml"), *render_panorama(scene_of(DEFAULT_STYLE, (0, 0)), 64),
                        fov_deg=185.0)[1] > 0  # fmt: skip
    assert 0.2 < (measured > 0).sum() / seen.sum() < 0.3
    src = FisheyeFolderSource(out, cache=tmp_path / "cache", progress=False)
    assert len(src) == 3 and src.camera_label(0) == "image_02"
    for i in range(3):
        _, depth, mask, _ = src.sample(i, size=32)
        assert mask.any() and set(depth[mask].tolist()) <= set(src.load(i)[1][src.load(i)[1] > 0].tolist())


def test_rendered_folder_read_back_sees_the_scene_along_each_model_ray(tmp_path):
    """The model view of a rendered WoodScape folder against the scene's panorama looked up along each model pixel's
    ray (the view's rays, not the writer's): depth within 2 % at the median."""
    out = tmp_path / "w"
    write_fisheye_folder("woodscape-fv", out, count=2, scale=0.25, panorama_height=256, progress=False)
    assert sorted(p.name for p in (out / "calib").iterdir()) == ["000000.json", "000001.json"]
    src = FisheyeFolderSource(out, cache=tmp_path / "cache", progress=False)
    size = 48
    _, depth, mask, curve = src.sample(0, size=size)
    rays, _, _ = view_rays(src.camera(0), size=size)
    # The writer's yaw for image 0, and the camera frame → panorama frame (x right, y up, forward −z).
    yaw = float(np.random.default_rng([0, 0, 7]).uniform(0, 360))
    x, y, z = rays[..., 0], -rays[..., 1], -rays[..., 2]
    pu = 0.5 * (1 + np.arctan2(x, -z) / np.pi) + yaw / 360
    pv = np.arccos(np.clip(y, -1, 1)) / np.pi
    _, pano_depth = render_panorama(scene_of(DEFAULT_STYLE, (0, 0)), 256)
    truth = panorama_lookup(pano_depth, pu, pv, order=0)
    rel = np.abs(depth[mask] - truth[mask]) / truth[mask]
    assert mask.mean() > 0.3 and np.median(rel) < 0.02 and np.mean(rel < 0.1) > 0.9


def test_fisheye_folder_command_errors_are_one_line(tmp_path, capsys):
    cal = tmp_path / "kd.yaml"
    matrix = "!!opencv-matrix\n   rows: {}\n   cols: {}\n   dt: d\n   data: [{}]\n"
    k, d = matrix.format(3, 3, "40., 0., 50., 0., 40., 50., 0., 0., 1."), matrix.format(4, 1, "0.01, 0., 0., 0.")
    cal.write_text(f"%YAML:1.0\n---\nK: {k}D: {d}")
    for camera, words in ((f"opencv:{cal}", "--image-size"), ("pinhole-9", "unknown --camera")):
        assert data_main(["fisheye-folder", "--camera", camera, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and words in err, err
    argv = ["fisheye-folder", "--camera", f"opencv:{cal}", "--image-size", "100", "100", "--out", str(tmp_path / "o"),
            "--count", "2", "--panorama-height", "32", "--no-progress"]  # fmt: skip
    assert data_main(argv) == 0
    src = FisheyeFolderSource(tmp_path / "o", cache=tmp_path / "cache", progress=False)
    assert src.camera(0).image_size == (100, 100)
