"""predict.py with a camera calibration (OpenCV fisheye, KITTI-360 MEI, ...): the photo is remapped to its radially
symmetric camera where it has non-radial terms, mapped to the model's view through its own lens, and the model samples
it through that lens."""

import math
import re

import cv2
import numpy as np
import pytest
from flax import nnx

from darswin_jax import calibration, models
from darswin_jax.camera import Camera, read_calibration
from darswin_jax.lens import UnifiedPolynomial
from darswin_jax.train.cli import predict_main
from darswin_jax.train.predict import calibrated_view, prepare_calibrated_photo

K = np.array([[75.0, 0.0, 161.0], [0.0, 75.0, 118.5], [0.0, 0.0, 1.0]])  # a 180° circle in the short side
D = np.array([0.02, -0.01, 0.003, -0.0004])
SIZE = (320, 240)  # (width, height)


def _photo(calib, width, height):
    """A photo whose red channel is (1 + cos θ) / 2 of each pixel's incidence angle θ under the calibration."""
    s = width / calib.image_size[0]
    x, y = np.meshgrid(np.arange(width), np.arange(height))
    rho = np.hypot(x + 0.5 - (calib.centre_xy[0] + 0.5) * s, y + 0.5 - (calib.centre_xy[1] + 0.5) * s)
    theta = calib.lens.angle_np(rho / (calib.focal_px * s))
    red = (1 + np.cos(theta)) / 2
    return np.stack([red, np.zeros_like(red), np.zeros_like(red)], -1).astype(np.float32)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_each_output_pixel_sees_the_ray_the_lens_puts_there(scale):
    calib = calibration.lens_from_opencv(K, D, SIZE)
    photo = _photo(calib, round(SIZE[0] * scale), round(SIZE[1] * scale))
    canvas, mask = prepare_calibrated_photo(photo, calib, size=64)
    t = np.linspace(-1.0, 1.0, 64)
    r = np.hypot(t[None, :], t[:, None])
    # Output radius |u| is the angle θ with θ_d(θ) = |u| · θ_d(87.5°), as in the training fisheyes.
    theta = calib.lens.angle_np(r * calib.lens.radius_np(np.float64(math.radians(87.5))))
    expected = (1 + np.cos(theta)) / 2
    inner = mask & (r < 0.95)  # the last pixels blend in the black border
    assert mask.sum() > 2800 and not mask[0, 0]
    error = np.abs(canvas[..., 0] - expected)[inner].max()
    assert error < 1.5e-3  # 4e-4 at full size, 7e-4 from the half-size photo
    # Read as the equidistant lens with the same rim, the pixels would be off by several times more (3e-3).
    assert np.abs(canvas[..., 0] - (1 + np.cos(r * math.radians(87.5))) / 2)[inner].max() > 3 * error
    # The photo's own circle (its short side) bounds the mask.
    rim = calib.focal_px * float(calib.lens.radius_np(np.float64(math.radians(87.5))))
    assert np.all(r[mask] * rim <= calib.circle_px + 1e-9)


def test_bad_calibrated_photos():
    calib = calibration.lens_from_opencv(K, D, SIZE)
    with pytest.raises(ValueError, match="aspect"):
        prepare_calibrated_photo(np.zeros((240, 240, 3), np.float32), calib)
    with pytest.warns(UserWarning, match="FOV is cut"):
        folding = calibration.lens_from_opencv(K, [-0.3, 0.0, 0.0, 0.0], SIZE)
    with pytest.raises(ValueError, match="folds at theta"):
        prepare_calibrated_photo(np.zeros((240, 320, 3), np.float32), folding)


# KITTI-360's image_02 (calibration/image_02.yaml) resized to a tenth of its 1400 px, as camodocal writes the file.
MEI_140 = """%YAML:1.0
---
model_type: MEI
camera_name: image_02
image_width: 140
image_height: 140
mirror_parameters:
   xi: 2.2134047507854890e+00
distortion_parameters:
   k1: 1.6798235660113681e-02
   k2: 1.6548773243373522e+00
   p1: 4.2223943394772046e-04
   p2: 4.2462134260997584e-04
projection_parameters:
   gamma1: 1.3363220825849971e+02
   gamma2: 1.3357883350012958e+02
   u0: 7.1194323510126321e+01
   v0: 7.0076498308221585e+01
"""


def _mei_photo(camera):
    """A photo whose red channel is (1 + cos θ) / 2 of each pixel's ray under the (non-radial) camera."""
    w, h = camera.image_size
    x, y = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = camera.unproject(np.stack([x, y], -1))
    red = np.where(np.isfinite(rays[..., 2]), (1 + rays[..., 2]) / 2, 0.0)
    return np.stack([red, np.zeros_like(red), np.zeros_like(red)], -1).astype(np.float32)


def test_calibrated_view_removes_the_non_radial_terms(tmp_path):
    path = tmp_path / "image_02.yaml"
    path.write_text(MEI_140)
    cam = read_calibration(path)
    assert not cam.is_radial
    photo = _mei_photo(cam)
    radial, radial_cam, valid = calibrated_view(photo, cam)
    assert radial_cam.is_radial and radial_cam.lens == cam.lens and radial_cam.centre_xy == (69.5, 69.5)
    with pytest.raises(ValueError, match="non-radial terms"):
        prepare_calibrated_photo(photo, cam)
    canvas, mask = prepare_calibrated_photo(radial, radial_cam, size=64, valid=valid)
    t = np.linspace(-1.0, 1.0, 64)
    r = np.hypot(t[None, :], t[:, None])
    theta = cam.lens.angle_np(r * cam.lens.radius_np(np.float64(math.radians(87.5))))
    inner = mask & (r < 0.95)
    assert inner.sum() > 2000
    assert np.abs(canvas[..., 0] - (1 + np.cos(theta)) / 2)[inner].max() < 3e-3
    # A half-size photo is the calibrated image resized; a radial camera passes through as it is.
    half = cv2.resize(photo, (70, 70), interpolation=cv2.INTER_AREA)
    _, half_cam, _ = calibrated_view(half, cam)
    assert half_cam.image_size == (70, 70) and half_cam.focal_px == pytest.approx(cam.focal_px / 2)
    opencv = Camera(calibration.lens_from_opencv(K, D, SIZE).lens, 75.0, (161.0, 118.5), SIZE)
    same, same_cam, none = calibrated_view(np.zeros((240, 320, 3), np.float32), opencv)
    assert same_cam is opencv and none is None
    with pytest.raises(ValueError, match="not the same aspect"):
        calibrated_view(np.zeros((100, 140, 3), np.float32), cam)
    # An OpenCV calibration without a size takes the photo's and says so.
    said = []
    bare = Camera(opencv.lens, 75.0, (161.0, 118.5))
    _, sized, _ = calibrated_view(np.zeros((240, 320, 3)), bare, announce=said.append, where="calibration c.yaml")
    assert sized.image_size == (320, 240)
    assert said == ["calibration c.yaml gives no image size: taking the photo's own, 320x240 px"]


@pytest.mark.slow
def test_predict_cli_with_a_calibration_file(tmp_path, capsys):
    model = models.DarSwinUnet(
        models.get_config("tiny", depths=(2, 2), num_heads=(1, 1)), rngs=nnx.Rngs(params=0, dropout=1)
    )
    run = models.save_model(model, tmp_path / "run", base="tiny")
    calib_path = str(tmp_path / "calib.yaml")
    fs = cv2.FileStorage(calib_path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", K)
    fs.write("D", D.reshape(4, 1))
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.release()
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), (_photo(calibration.lens_from_opencv(K, D, SIZE), *SIZE) * 255).astype(np.uint8))
    out = tmp_path / "depth"
    code = predict_main([str(photo), "--calib", calib_path, "--workdir", str(run), "--out", str(out)])
    assert code == 0
    depth = np.load(out.with_suffix(".npy"))
    assert depth.shape == (64, 64) and np.all(depth >= 0) and (depth > 0).sum() > 2000
    assert out.with_suffix(".png").is_file()
    with pytest.raises(SystemExit):
        predict_main([str(photo), "--calib", calib_path, "--xi", "0.5"])
    assert "not allowed with argument" in capsys.readouterr().err
    # K and D only, as most cv2.fisheye.calibrate scripts save them: the photo's own size, said in one line.
    bare_path = str(tmp_path / "bare.yaml")
    fs = cv2.FileStorage(bare_path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", K)
    fs.write("D", D.reshape(4, 1))
    fs.release()
    assert predict_main([str(photo), "--calib", bare_path, "--workdir", str(run), "--out", str(tmp_path / "b")]) == 0
    said = capsys.readouterr().out.splitlines()
    assert said[0] == f"calibration {bare_path} gives no image size: taking the photo's own, 320x240 px"
    np.testing.assert_array_equal(np.load(tmp_path / "b.npy"), depth)
    # KITTI-360's MEI camera (ξ = 2.2, γ1 ≠ γ2, p1 p2): remapped, then sampled through its unified polynomial.
    mei_path = tmp_path / "image_02.yaml"
    mei_path.write_text(MEI_140)
    mei_photo = tmp_path / "mei.png"
    cv2.imwrite(str(mei_photo), (_mei_photo(read_calibration(mei_path)) * 255).astype(np.uint8))
    code = predict_main([str(mei_photo), "--calib", str(mei_path), "--workdir", str(run), "--out", str(tmp_path / "m")])
    assert code == 0
    depth = np.load(tmp_path / "m.npy")
    assert depth.shape == (64, 64) and np.all(depth >= 0) and (depth > 0).sum() > 2000
    assert isinstance(read_calibration(mei_path).lens, UnifiedPolynomial)
    # --circle auto: the photo's own circle, said in one line; refused with a calibration, which places the photo.
    disc = tmp_path / "disc.png"
    cv2.imwrite(str(disc), (_disc_photo(330, 260, 190.5, 136.5, 100.0) * 255).astype(np.uint8))
    args = [str(disc), "--xi", "0.6", "--circle", "auto", "--workdir", str(run), "--out", str(tmp_path / "d")]
    capsys.readouterr()
    assert predict_main(args) == 0
    said = capsys.readouterr().out.splitlines()
    m = re.match(r"image circle: centre \(([\d.]+), ([\d.]+)\) px, radius ([\d.]+) px", said[0])
    assert m and np.allclose([float(v) for v in m.groups()], [190.5, 136.5, 100.0], atol=0.5), said
    code = predict_main([str(photo), "--calib", calib_path, "--circle", "auto", "--workdir", str(run)])
    assert code == 2 and "--circle does not apply with --calib" in capsys.readouterr().err


def _disc_photo(width, height, cx, cy, radius, seed=0, supersample=4):
    """A photo of a textured disc (brightness 0.25-1, with dark blobs that touch its rim) on black, drawn at
    `supersample` x and area-averaged, so that its rim is antialiased as a lens' image circle is."""
    rng = np.random.default_rng(seed)
    s = supersample
    y, x = np.mgrid[: height * s, : width * s]
    # Pixel (i, j) of the photo covers [j - 0.5, j + 0.5]: its sub-pixel centres.
    px, py = (x + 0.5) / s - 0.5, (y + 0.5) / s - 0.5
    inside = np.hypot(px - cx, py - cy) <= radius
    tex = cv2.resize(rng.uniform(0.25, 1.0, (12, 12)).astype(np.float32), (width * s, height * s))
    for angle in rng.uniform(0, 2 * np.pi, 3):  # dark content at the rim: not part of the circle's edge
        bx, by = cx + radius * np.cos(angle), cy + radius * np.sin(angle)
        tex[np.hypot(px - bx, py - by) < 0.15 * radius] = 0.0
    img = np.where(inside, tex, 0.0).astype(np.float32)
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return np.repeat(img[..., None], 3, axis=-1)


@pytest.mark.parametrize(
    "size, circle",
    [((400, 300), (180.3, 140.7, 100.0)), ((400, 300), (200.5, 149.5, 170.0)), ((256, 256), (127.5, 127.5, 128.0))],
    ids=["off-centre", "cut-above-and-below", "inscribed"],
)
def test_find_image_circle_against_a_drawn_circle(size, circle):
    from darswin_jax.train.predict import find_image_circle

    found = find_image_circle(_disc_photo(*size, *circle))
    assert found is not None
    cx, cy, r = circle
    assert abs(found.cx - cx) < 0.3 and abs(found.cy - cy) < 0.3, found
    assert abs(found.radius - r) < 0.5, found
    assert 0.3 <= found.seen <= 1.0


def test_no_image_circle_in_a_full_frame_or_black_photo():
    from darswin_jax.train.predict import find_image_circle

    assert find_image_circle(_disc_photo(300, 200, 150.0, 100.0, 400.0)) is None  # the circle beyond every side
    assert find_image_circle(np.zeros((100, 120, 3), np.float32)) is None
    # A bright square on black has an edge, but not a circle's.
    square = np.zeros((200, 200, 3), np.float32)
    square[40:160, 40:160] = 0.8
    assert find_image_circle(square) is None


def test_a_found_circle_reads_the_photo_as_its_inscribed_square():
    from darswin_jax.train.predict import find_image_circle, prepare_photo

    inscribed = _disc_photo(200, 200, 99.5, 99.5, 100.0, seed=3)
    frame = np.zeros((260, 330, 3), np.float32)
    frame[37:237, 91:291] = inscribed  # the same circle, off-centre in a larger frame
    found = find_image_circle(frame)
    a, mask_a = prepare_photo(inscribed, 0.6, size=64)
    b, mask_b = prepare_photo(frame, 0.6, size=64, circle=found)
    np.testing.assert_array_equal(mask_a, mask_b)
    assert np.abs(a - b).mean() < 0.01, np.abs(a - b).mean()
    # Without it the frame's centred square holds another circle.
    c, _ = prepare_photo(frame, 0.6, size=64)
    assert np.abs(a - c).mean() > 0.05
