"""calibration: an OpenCV fisheye calibration file read as a lens, its centre and focal length."""

import math
import warnings

import cv2
import numpy as np
import pytest

import darswin_jax as dj


def _calibration(rng):
    f = rng.uniform(280, 320)
    K = np.array([[f, 0, 639.5 + rng.uniform(-3, 3)], [0, f * 1.001, 479.5 + rng.uniform(-3, 3)], [0, 0, 1]])
    D = np.array([[0.02], [-0.01], [0.003], [-0.0004]])
    return K, D


@pytest.mark.parametrize("seed", range(4))
def test_kannala_brandt_is_opencv_fisheye(seed):
    rng = np.random.default_rng(seed)
    f = rng.uniform(150, 400)
    K = np.array([[f, 0, rng.uniform(300, 340)], [0, f, rng.uniform(220, 260)], [0, 0, 1]])
    D = rng.normal(size=4) * np.array([0.05, 0.02, 0.01, 0.002])
    curve = dj.KannalaBrandt.from_coeffs(D)
    theta = rng.uniform(0.0, min(math.radians(85), 0.9 * curve.max_angle()), 64)  # where the random lens increases
    phi = rng.uniform(0.0, 2 * math.pi, 64)
    points = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    pixels, _ = cv2.fisheye.projectPoints(points[:, None, :], np.zeros(3), np.zeros(3), K, D)
    r_cv = np.hypot(pixels[:, 0, 0] - K[0, 2], pixels[:, 0, 1] - K[1, 2])
    np.testing.assert_allclose(curve.radius_np(theta, f), r_cv, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(curve.radius(theta)) * f, r_cv, rtol=2e-6)
    # The inverse recovers OpenCV's incidence angles from its pixels.
    np.testing.assert_allclose(curve.angle_np(r_cv, f), theta, atol=1e-9)


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".xml"])
def test_lens_from_opencv_reads_filestorage(tmp_path, suffix):
    K, D = _calibration(np.random.default_rng(0))
    path = str(tmp_path / f"calib{suffix}")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", K)
    fs.write("D", D)
    fs.write("image_width", 1280)
    fs.write("image_height", 960)
    fs.release()
    calib = dj.lens_from_opencv(path)
    assert (
        calib == dj.lens_from_opencv(K, D, (1280, 960)) == dj.lens_from_opencv(path, image_size=np.array([1280, 960]))
    )
    assert calib.lens == dj.KannalaBrandt(0.02, -0.01, 0.003, -0.0004)
    assert calib.image_size == (1280, 960)
    assert calib.centre_xy == (K[0, 2], K[1, 2])
    focal = (K[0, 0] + K[1, 1]) / 2
    assert calib.focal_px == pytest.approx(focal)
    circle = min(K[0, 2] + 0.5, K[1, 2] + 0.5, 1279.5 - K[0, 2], 959.5 - K[1, 2])
    assert calib.circle_px == pytest.approx(circle)
    # The rim of the FOV lands on the circle.
    rim = calib.lens.radius_np(np.float64(math.radians(calib.fov_deg) / 2), calib.focal_px)
    assert rim == pytest.approx(circle, rel=1e-9)
    assert 170 < calib.fov_deg < 200
    calib.lens.check(calib.fov_deg)


def test_lens_from_opencv_cuts_the_fov_at_a_fold_and_refuses_bad_calibrations(tmp_path):
    K = np.array([[200.0, 0, 500], [0, 200, 500], [0, 0, 1]])
    with pytest.warns(UserWarning, match="FOV is cut"):
        calib = dj.lens_from_opencv(K, [-0.2, 0.0, 0.0, 0.0], (1000, 1000))
    fold = math.degrees(dj.KannalaBrandt(-0.2).max_angle())
    assert calib.fov_deg == pytest.approx(2 * fold * 0.99)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="not radially symmetric"):
            dj.lens_from_opencv(
                np.diag([200.0, 220.0, 1.0]) + [[0, 0, 500], [0, 0, 500], [0, 0, 0]], np.zeros(4), (1000, 1000)
            )
        with pytest.raises(ValueError, match="pinhole model"):
            dj.lens_from_opencv(K, np.zeros(5), (1000, 1000))
        with pytest.raises(ValueError, match="3 x 3"):
            dj.lens_from_opencv(K[:2], np.zeros(4), (1000, 1000))
        with pytest.raises(ValueError, match="finite"):
            dj.lens_from_opencv(K, [float("nan"), 0, 0, 0], (1000, 1000))
        with pytest.raises(ValueError, match="outside"):
            dj.lens_from_opencv(K, np.zeros(4), (400, 400))
        with pytest.raises(ValueError, match="image size"):
            dj.lens_from_opencv(K, np.zeros(4))
        path = str(tmp_path / "partial.yaml")
        fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
        fs.write("camera_matrix", K)
        fs.release()
        with pytest.raises(ValueError, match="no distortion coefficients"):
            dj.lens_from_opencv(path, image_size=(1000, 1000))
        with pytest.raises(FileNotFoundError):
            dj.lens_from_opencv(str(tmp_path / "missing.yaml"))
