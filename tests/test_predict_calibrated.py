"""predict.py with an OpenCV fisheye calibration: the photo is mapped to the model's view through its own lens, and
the model samples it through that lens."""

import math

import cv2
import numpy as np
import pytest
from flax import nnx

from darswin_jax import calibration, models
from darswin_jax.train.cli import predict_main
from darswin_jax.train.predict import prepare_calibrated_photo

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
