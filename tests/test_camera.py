"""darswin_jax.camera: each calibration format read and projected exactly as its published equations (written out
again here, not called from the package), project / unproject round trips, the remap of the non-radial terms against
a per-pixel brute-force solve, and every bad input with its message."""

import json
import math
import re

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

import darswin_jax as dj
from darswin_jax import calibration
from darswin_jax.camera import Camera, radial_map, read_calibration, remap_to_radial

# KITTI-360's fisheye calibrations, calibration/image_02.yaml and image_03.yaml of the dataset's calibration archive
# (camodocal's MEI model), the values as public KITTI-360 loaders reproduce them digit for digit (e.g. the
# camera_params_02 / _03 of Depth Any Camera's KITTI-360 dataset class).
KITTI360 = {
    "image_02": dict(
        xi=2.2134047507854890e00,
        k1=1.6798235660113681e-02,
        k2=1.6548773243373522e00,
        p1=4.2223943394772046e-04,
        p2=4.2462134260997584e-04,
        gamma1=1.3363220825849971e03,
        gamma2=1.3357883350012958e03,
        u0=7.1694323510126321e02,
        v0=7.0576498308221585e02,
    ),
    "image_03": dict(
        xi=2.5535139132482758e00,
        k1=4.9370396274089505e-02,
        k2=4.5068455478645308e00,
        p1=1.3477698472982495e-03,
        p2=-7.0340482615055284e-04,
        gamma1=1.4854388981875156e03,
        gamma2=1.4849477411748708e03,
        u0=6.9888316784030962e02,
        v0=6.9814541887723055e02,
    ),
}
# WoodScape's front camera, scripts/calibration/front.json of github.com/valeoai/WoodScape (1280 x 966).
WOODSCAPE_FV = {
    "extrinsic": {
        "quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
        "translation": [3.7484, 0.0, 0.6601699999999999],
    },
    "intrinsic": {
        "aspect_ratio": 1.0,
        "cx_offset": 3.942,
        "cy_offset": -3.093,
        "height": 966.0,
        "k1": 339.749,
        "k2": -31.988,
        "k3": 48.275,
        "k4": -7.201,
        "model": "radial_poly",
        "poly_order": 4,
        "width": 1280.0,
    },
    "name": "FV",
}


def _mei_yaml(name, c, width=1400, height=1400):
    """The file as camodocal's CataCamera::Parameters::writeToYamlFile (cv::FileStorage) writes it."""
    return (
        f"%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {name}\nimage_width: {width}\nimage_height: {height}\n"
        f"mirror_parameters:\n   xi: {c['xi']!r}\n"
        f"distortion_parameters:\n   k1: {c['k1']!r}\n   k2: {c['k2']!r}\n   p1: {c['p1']!r}\n   p2: {c['p2']!r}\n"
        f"projection_parameters:\n   gamma1: {c['gamma1']!r}\n   gamma2: {c['gamma2']!r}\n"
        f"   u0: {c['u0']!r}\n   v0: {c['v0']!r}\n"
    )


def _mei_project(points, c, tangential=True):
    """camodocal CataCamera::spaceToPlane: z = P_z + ξ |P|, p_u = (P_x, P_y) / z, p_d = p_u + distortion(p_u),
    (u, v) = (γ1 p_d,x + u0, γ2 p_d,y + v0); distortion = radial k1 ρ² + k2 ρ⁴ and Brown's p1, p2."""
    p1, p2 = (c["p1"], c["p2"]) if tangential else (0.0, 0.0)
    z = points[:, 2] + c["xi"] * np.linalg.norm(points, axis=1)
    mx, my = points[:, 0] / z, points[:, 1] / z
    rho2 = mx * mx + my * my
    rad = c["k1"] * rho2 + c["k2"] * rho2 * rho2
    dx = mx * rad + 2.0 * p1 * mx * my + p2 * (rho2 + 2.0 * mx * mx)
    dy = my * rad + 2.0 * p2 * mx * my + p1 * (rho2 + 2.0 * my * my)
    return np.stack([c["gamma1"] * (mx + dx) + c["u0"], c["gamma2"] * (my + dy) + c["v0"]], -1)


def _woodscape_project(points, intr):
    """WoodScape scripts/calibration/calibration_readme.txt: chi = sqrt(X² + Y²), theta = arctan2(chi, Z),
    rho = k1 θ + k2 θ² + k3 θ³ + k4 θ⁴, u = rho X / chi + cx + width / 2 − 0.5, v = rho Y / chi · aspect_ratio +
    cy + height / 2 − 0.5."""
    x, y, z = points.T
    chi = np.sqrt(x**2 + y**2)
    theta = np.arctan2(chi, z)
    rho = intr["k1"] * theta + intr["k2"] * theta**2 + intr["k3"] * theta**3 + intr["k4"] * theta**4
    u = rho * x / chi + intr["cx_offset"] + intr["width"] / 2 - 0.5
    v = rho * y / chi * intr["aspect_ratio"] + intr["cy_offset"] + intr["height"] / 2 - 0.5
    return np.stack([u, v], -1)


def _rays(rng, n, theta_max):
    """n random unit rays up to incidence angle theta_max (rad), and a random distance each."""
    theta = np.arccos(rng.uniform(math.cos(theta_max), 1.0, n))
    phi = rng.uniform(0.0, 2 * math.pi, n)
    unit = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return unit, unit * rng.uniform(0.2, 50.0, (n, 1))


def _angle_between(a, b):
    return np.arccos(np.clip(np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1), -1, 1))


def _round_trips(cam, points, unit):
    """unproject(project(P)) is P's direction (1e-5 rad); project(unproject(uv)) is uv (1e-3 px)."""
    uv = cam.project(points)
    assert np.all(np.isfinite(uv))
    assert _angle_between(cam.unproject(uv), unit).max() < 1e-5
    width, height = cam.image_size
    grid = np.stack(np.meshgrid(np.linspace(0, width - 1, 37), np.linspace(0, height - 1, 29)), -1).reshape(-1, 2)
    rays = cam.unproject(grid)
    ok = np.all(np.isfinite(rays), -1)
    assert ok.mean() > 0.5
    assert np.abs(cam.project(rays[ok]) - grid[ok]).max() < 1e-3
    return uv


@pytest.mark.parametrize("name", sorted(KITTI360))
def test_kitti360_mei(tmp_path, name):
    c = KITTI360[name]
    path = tmp_path / f"{name}.yaml"
    path.write_text(_mei_yaml(name, c))
    cam = read_calibration(path)
    focal = (c["gamma1"] + c["gamma2"]) / 2
    assert cam.source == "MEI" and cam.name == name and cam.image_size == (1400, 1400)
    assert cam.lens == dj.UnifiedPolynomial(c["xi"], c["k1"], c["k2"])
    assert cam.focal_px == pytest.approx(focal) and cam.centre_xy == (c["u0"], c["v0"])
    assert cam.scale_xy == pytest.approx((c["gamma1"] / focal, c["gamma2"] / focal), rel=1e-15)
    assert cam.tangential == (c["p1"], c["p2"]) and not cam.is_radial
    # ξ > 2: the curve folds at cos θ = −1/ξ, past 110°; rays up to 105° (the image circle is about 190°).
    assert math.degrees(cam.max_angle) == pytest.approx(math.degrees(math.acos(-1 / c["xi"])), abs=1e-9)
    unit, points = _rays(np.random.default_rng(2), 3000, math.radians(105))
    uv = _round_trips(cam, points, unit)
    np.testing.assert_allclose(uv, _mei_project(points, c), rtol=0, atol=1e-6)
    # The KITTI-360 devkit's CameraFisheye.cam2image leaves out p1, p2: up to half a pixel off inside the image.
    inside = cam.in_image(uv)
    assert np.abs(_mei_project(points, c, tangential=False) - uv)[inside].max() > 0.2
    # Beyond the fold, at the origin or not finite: no pixel.
    fold = math.acos(-1 / c["xi"])
    past = np.array([[math.sin(fold + 0.01), 0.0, math.cos(fold + 0.01)], [0.0, 0.0, 0.0], [np.inf, 0.0, 1.0]])
    assert np.all(np.isnan(cam.project(past)))
    assert np.all(np.isfinite(cam.project([[math.sin(fold - 0.01), 0.0, math.cos(fold - 0.01)]])))


def _woodscape(**changes):
    data = json.loads(json.dumps(WOODSCAPE_FV))
    data["intrinsic"].update(changes)
    return data


def _woodscape_camera(folder, **changes):
    path = folder / "woodscape.json"
    path.write_text(json.dumps(_woodscape(**changes)))
    return read_calibration(path)


@pytest.mark.parametrize("changes", [{}, {"aspect_ratio": 1.03, "cx_offset": -7.5, "cy_offset": 11.25}])
def test_woodscape(tmp_path, changes):
    data = _woodscape(**changes)
    path = tmp_path / "00001_FV.json"
    path.write_text(json.dumps(data))
    cam = read_calibration(path)
    intr = data["intrinsic"]
    assert cam.source == "WoodScape" and cam.name == "FV" and cam.image_size == (1280, 966)
    assert cam.focal_px == intr["k1"] and cam.scale_xy == (1.0, intr["aspect_ratio"])
    assert cam.centre_xy == (640 + intr["cx_offset"] - 0.5, 483 + intr["cy_offset"] - 0.5)
    assert cam.lens == dj.ThetaPolynomial(intr["k2"] / intr["k1"], intr["k3"] / intr["k1"], intr["k4"] / intr["k1"])
    assert cam.is_radial == (intr["aspect_ratio"] == 1.0)
    # Rays up to 100°: the FV image reaches about 95° across its width (cut above and below).
    unit, points = _rays(np.random.default_rng(3), 3000, math.radians(100))
    uv = _round_trips(cam, points, unit)
    np.testing.assert_allclose(uv, _woodscape_project(points, intr), rtol=0, atol=1e-6)
    assert cam.in_image([[1279.4, 483.0]])[0] and not cam.in_image([[1279.5, 483.0]])[0]


@pytest.mark.parametrize("suffix", [".yaml", ".json", ".xml"])
def test_opencv_fisheye(tmp_path, suffix):
    # fx != fy and a skew: cv2.fisheye.calibrate stores the skew α as K[0, 1] = fx α, projectPoints takes it as alpha.
    K = np.array([[301.5, 1.2, 322.7], [0.0, 297.0, 236.1], [0.0, 0.0, 1.0]])
    D = np.array([0.021, -0.008, 0.0025, -0.0004])
    path = str(tmp_path / f"calib{suffix}")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", K)
    fs.write("D", D.reshape(4, 1))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    cam = read_calibration(path)
    assert cam.source == "OpenCV fisheye" and cam.image_size == (640, 480) and not cam.is_radial
    assert cam.lens == dj.KannalaBrandt(*D)
    unit, points = _rays(np.random.default_rng(4), 2000, math.radians(85))  # cv2.fisheye: in front of the camera
    uv = _round_trips(cam, points, unit)
    want, _ = cv2.fisheye.projectPoints(points[:, None], np.zeros(3), np.zeros(3), K, D, alpha=K[0, 1] / K[0, 0])
    np.testing.assert_allclose(uv, want[:, 0], rtol=0, atol=1e-6)
    # Without a skew, cv2.fisheye.undistortPoints (which reads no skew) gives the same rays (x/z, y/z).
    flat = Camera(cam.lens, cam.focal_px, cam.centre_xy, cam.image_size, scale_xy=cam.scale_xy)
    K0 = K.copy()
    K0[0, 1] = 0.0
    pixels, _ = cv2.fisheye.projectPoints(points[:, None], np.zeros(3), np.zeros(3), K0, D)
    np.testing.assert_allclose(flat.project(points), pixels[:, 0], rtol=0, atol=1e-6)
    plane = cv2.fisheye.undistortPoints(pixels, K0, D)[:, 0]
    rays = flat.unproject(pixels[:, 0])
    np.testing.assert_allclose(rays[:, :2] / rays[:, 2:], plane, rtol=0, atol=1e-6)


def test_opencv_k_and_d_only_and_the_old_reader(tmp_path):
    K = np.array([[200.0, 0.0, 319.5], [0.0, 200.0, 239.5], [0.0, 0.0, 1.0]])
    path = str(tmp_path / "calib.yaml")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array([0.01, 0.0, 0.0, 0.0]))
    fs.release()
    cam = read_calibration(path)
    assert cam.image_size is None and cam.is_radial
    with pytest.raises(ValueError, match="needs the camera's image size"):
        cam.radial_camera()
    sized = read_calibration(path, image_size=(640, 480))
    assert sized == cam.with_image_size((640, 480))
    # The same camera as calibration.lens_from_opencv's (which predict.py used before cameras).
    old = calibration.lens_from_opencv(path, image_size=(640, 480))
    assert read_calibration(old) == Camera(old.lens, old.focal_px, old.centre_xy, (640, 480), source="OpenCV fisheye")
    assert sized.circle_px == old.circle_px and sized.fov_deg == pytest.approx(old.fov_deg, rel=1e-12)


def test_lens_specs(tmp_path):
    cam = read_calibration("kb:0.02,-0.01,0.003,-0.0004", image_size=(65, 49), fov_deg=190.0)
    assert cam.source == "lens spec" and cam.centre_xy == (32.0, 24.0) and cam.is_radial
    # The 190° circle passes through the centres of the shorter side's edge pixels.
    rim = math.radians(95.0)
    np.testing.assert_allclose(cam.project([[math.sin(rim), 0, math.cos(rim)], [0, -math.sin(rim), math.cos(rim)]]),
                               [[32.0 + 24.0, 24.0], [32.0, 0.0]], atol=1e-9)  # fmt: skip
    spec_file = tmp_path / "lens.txt"
    spec_file.write_text("# the lens of a synthetic set\nunified:0.6\n")
    assert read_calibration(spec_file, image_size=(64, 64)).lens == dj.UnifiedLens(0.6)
    assert read_calibration("theta-poly:0,0,0", image_size=(64, 64)).lens == dj.ThetaPolynomial()


@pytest.mark.slow
def test_jax_project_unproject():
    c = KITTI360["image_02"]
    focal = (c["gamma1"] + c["gamma2"]) / 2
    cam = Camera(
        dj.UnifiedPolynomial(c["xi"], c["k1"], c["k2"]),
        focal,
        (c["u0"], c["v0"]),
        (1400, 1400),
        scale_xy=(c["gamma1"] / focal, c["gamma2"] / focal),
        tangential=(c["p1"], c["p2"]),
    )
    unit, points = _rays(np.random.default_rng(5), 500, math.radians(100))
    uv = jax.jit(cam.project)(jnp.asarray(points, jnp.float32))
    assert isinstance(uv, jax.Array)
    np.testing.assert_allclose(np.asarray(uv), cam.project(points), atol=2e-3)  # float32 at ~1000 px
    rays = jax.jit(cam.unproject)(jnp.asarray(cam.project(points), jnp.float32))
    assert _angle_between(np.asarray(rays, np.float64), unit).max() < 1e-5
    assert np.all(np.isnan(np.asarray(cam.project(jnp.zeros((1, 3))))))


def test_radial_camera_and_resized(tmp_path):
    cam = _woodscape_camera(tmp_path, aspect_ratio=1.05)
    radial = cam.radial_camera()
    assert radial.is_radial and radial.lens == cam.lens and radial.focal_px == cam.focal_px
    assert radial.centre_xy == (639.5, 482.5) and radial.image_size == (1280, 966)
    assert cam.radial_camera((1400, 1000)).centre_xy == (699.5, 499.5)
    # A resized image: every pixel moves as (u + 0.5) · W' / W − 0.5, per axis.
    half = cam.resized((640, 400))
    unit, points = _rays(np.random.default_rng(6), 300, math.radians(95))
    scale = np.array([640 / 1280, 400 / 966])
    np.testing.assert_allclose(half.project(points), (cam.project(points) + 0.5) * scale - 0.5, atol=1e-9)
    assert _angle_between(half.unproject(half.project(points)), unit).max() < 1e-7  # arccos' float64 floor


# A small MEI camera with strong non-radial terms (γ1 ≠ γ2, tangential, principal point off centre) and a small
# OpenCV camera with fx ≠ fy and a skew: the remap is checked on them pixel by pixel.
SMALL_MEI = dict(xi=1.8, k1=0.05, k2=0.3, p1=0.012, p2=-0.009, gamma1=26.4, gamma2=24.6, u0=18.9, v0=13.2)
SMALL_KB = dict(K=np.array([[12.3, 0.3, 17.2], [0.0, 11.6, 14.1], [0.0, 0.0, 1.0]]), D=np.array([0.03, -0.01, 0, 0]))
SMALL_SIZE = (36, 28)


def _small_camera(kind):
    if kind == "mei":
        c = SMALL_MEI
        f = (c["gamma1"] + c["gamma2"]) / 2
        cam = Camera(
            dj.UnifiedPolynomial(c["xi"], c["k1"], c["k2"]),
            f,
            (c["u0"], c["v0"]),
            SMALL_SIZE,
            scale_xy=(c["gamma1"] / f, c["gamma2"] / f),
            tangential=(c["p1"], c["p2"]),
            source="MEI",
        )

        def forward(rays):
            return _mei_project(rays, c)

        def radial_r(theta):  # the radial camera's own curve, in px: f · m (1 + k1 m² + k2 m⁴)
            m = np.sin(theta) / (np.cos(theta) + c["xi"])
            return f * m * (1 + c["k1"] * m**2 + c["k2"] * m**4)

        return cam, forward, radial_r
    K, D = SMALL_KB["K"], SMALL_KB["D"]
    f = (K[0, 0] + K[1, 1]) / 2
    cam = Camera(
        dj.KannalaBrandt(*D),
        f,
        (K[0, 2], K[1, 2]),
        SMALL_SIZE,
        scale_xy=(K[0, 0] / f, K[1, 1] / f),
        skew=K[0, 1] / f,
        source="OpenCV fisheye",
    )

    def forward(rays):  # cv2.fisheye's equations (projectPoints, with θ = atan2(χ, z) so that z < 0 works too)
        chi = np.hypot(rays[:, 0], rays[:, 1])
        theta = np.arctan2(chi, rays[:, 2])
        t2 = theta**2
        theta_d = theta * (1 + D[0] * t2 + D[1] * t2**2 + D[2] * t2**3 + D[3] * t2**4)
        scale = np.divide(theta_d, chi, out=np.ones_like(chi), where=chi > 0)  # θ_d / χ → 1 on the axis
        x, y = scale * rays[:, 0], scale * rays[:, 1]
        return np.stack([K[0, 0] * (x + K[0, 1] / K[0, 0] * y) + K[0, 2], K[1, 1] * y + K[1, 2]], -1)

    def radial_r(theta):
        t2 = theta**2
        return f * theta * (1 + D[0] * t2 + D[1] * t2**2 + D[2] * t2**3 + D[3] * t2**4)

    return cam, forward, radial_r


def _ray(ab):
    """The unit ray at θ = |(a, b)|, azimuth atan2(b, a) (smooth through the axis, unlike (θ, φ))."""
    theta = np.hypot(ab[..., 0], ab[..., 1])
    phi = np.arctan2(ab[..., 1], ab[..., 0])
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def _solve_rays(targets, project, theta_max):
    """For each target pixel, the ray with incidence angle below `theta_max` that `project` (the format's own
    equations) puts there, by brute force: the nearest of a dense grid of projected rays, polished by Newton steps
    with a finite-difference Jacobian. NaN where no such ray lands on the pixel (to 1e-9 px)."""
    theta, phi = np.meshgrid(np.linspace(0, theta_max, 240), np.linspace(-math.pi, math.pi, 480), indexing="ij")
    grid = np.stack([theta * np.cos(phi), theta * np.sin(phi)], -1).reshape(-1, 2)
    landed = project(_ray(grid))
    ok = np.all(np.isfinite(landed), -1)
    ab = grid[ok][cKDTree(landed[ok]).query(targets)[1]]
    h = 1e-7
    for _ in range(30):
        residual = project(_ray(ab)) - targets
        jac = np.stack([(project(_ray(ab + d)) - project(_ray(ab - d))) / (2 * h) for d in ([h, 0.0], [0.0, h])], -1)
        step = np.linalg.solve(jac, residual[..., None])[..., 0]
        ab = ab - np.clip(step, -0.2, 0.2)
    done = (np.abs(project(_ray(ab)) - targets).max(-1) < 1e-9) & (np.hypot(ab[:, 0], ab[:, 1]) < theta_max)
    return np.where(done[:, None], _ray(ab), np.nan)


@pytest.mark.parametrize("kind", ["mei", "opencv"])
def test_remap_to_radial_against_a_brute_force_solve(kind):
    cam, forward, radial_r = _small_camera(kind)
    width, height = SMALL_SIZE
    target = cam.radial_camera()
    v, u = np.meshgrid(np.arange(height, dtype=float), np.arange(width, dtype=float), indexing="ij")
    out_px = np.stack([u, v], -1).reshape(-1, 2)
    # Each output pixel's ray through the radial camera's curve (solved per pixel), then the calibrated image's pixel
    # of that ray by the format's equations.
    centre = np.array(target.centre_xy)

    def radial_project(rays):  # the radial camera by its own curve
        chi = np.hypot(rays[:, 0], rays[:, 1])
        r = radial_r(np.arctan2(chi, rays[:, 2]))
        return centre + r[:, None] * rays[:, :2] / np.maximum(chi, 1e-300)[:, None]

    rays = _solve_rays(out_px, radial_project, cam.max_angle)
    solved = np.all(np.isfinite(rays), -1)
    map_x, map_y = radial_map(cam)
    got = np.stack([map_x, map_y], -1).reshape(-1, 2)
    # Where the solve finds the ray the map has its pixel, and the pixels it misses lie beyond the lens' reach.
    reach = np.hypot(*(out_px - centre).T) / (cam.focal_px * cam.lens.max_radius())
    assert solved.mean() > 0.5 and np.all(solved[reach < 0.999]) and np.all(np.isnan(got[reach > 1.0 + 1e-9]))
    np.testing.assert_allclose(got[solved], forward(rays[solved]), rtol=0, atol=1e-6)
    # An image whose value is a smooth function of each pixel's ray (its ray solved per pixel of the calibrated
    # camera) remaps to that function of the output pixels' rays, up to bilinear interpolation.
    src_rays = _solve_rays(out_px, forward, cam.max_angle).reshape(height, width, 3)

    def value(r):
        return 0.5 + 0.3 * r[..., 0] + 0.2 * r[..., 1] * r[..., 2] + 0.1 * r[..., 2] ** 2

    src_ok = np.isfinite(src_rays[..., 0])
    image = np.where(src_ok[..., None], value(src_rays)[..., None], 0.0).astype(np.float32)
    out, valid = remap_to_radial(image, cam, mask=src_ok)
    expected = value(rays).reshape(height, width)
    with np.errstate(invalid="ignore"):
        inside = (got[:, 0] >= 0) & (got[:, 0] <= width - 1) & (got[:, 1] >= 0) & (got[:, 1] <= height - 1)
    assert np.all(inside[valid.reshape(-1)]) and valid.mean() > 0.4
    check = valid & solved.reshape(height, width)
    # The output is the bilinear interpolation of the input at the brute-force positions (scipy's order-1 spline) ...
    brute = np.full((height * width, 2), np.nan)
    brute[solved] = forward(rays[solved])
    at = map_coordinates(image[..., 0].astype(np.float64), [brute[:, 1], brute[:, 0]], order=1, cval=np.nan)
    np.testing.assert_allclose(out[..., 0][check], at.reshape(height, width)[check], rtol=0, atol=1e-6)
    # ... so it is the function of the output rays up to interpolation between the input's pixels.
    error = np.abs(out[..., 0] - expected)[check].max()
    assert error < 1e-2
    # Read as if the camera were radially symmetric (the non-radial terms ignored), the rays land a pixel away.
    naive_x, naive_y = radial_map(Camera(cam.lens, cam.focal_px, cam.centre_xy, cam.image_size))
    naive = np.stack([naive_x, naive_y], -1).reshape(-1, 2)
    assert np.nanmax(np.abs(naive[solved] - brute[solved])) > 0.7
    # Nearest: every output value is one input pixel, the one nearest to the map; a masked input pixel is no value.
    mask = np.ones((height, width), bool)
    mask[10:14, 20:24] = False
    near, near_valid = remap_to_radial(image[..., 0], cam, nearest=True, mask=mask)
    finite = np.isfinite(map_x) & np.isfinite(map_y)
    col = np.floor(np.where(finite, map_x, -9) + 0.5).astype(int)
    row = np.floor(np.where(finite, map_y, -9) + 0.5).astype(int)
    inside = finite & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    hit = inside & mask[np.clip(row, 0, height - 1), np.clip(col, 0, width - 1)]
    assert np.array_equal(near_valid, hit) and hit.sum() < inside.sum()
    assert near.dtype == np.float32 and np.array_equal(near[hit], image[row[hit], col[hit], 0])
    assert np.all(near[~hit] == 0)
    # A larger output canvas keeps the same rays about its own centre.
    big_x, _ = radial_map(cam, (width + 10, height + 6))
    np.testing.assert_allclose(big_x[3:-3, 5:-5], map_x, atol=1e-9, equal_nan=True)


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
    return path


MEI_02 = _mei_yaml("image_02", KITTI360["image_02"])


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("a.yaml", "%YAML:1.0\n---\nfoo: 1\nbar: 2\n", r"a.yaml: unknown calibration format \(keys foo, bar"),
        ("a.json", '{"camera": {"fx": 1}}', r"a.json: unknown calibration format \(JSON holding camera"),
        ("a.yaml", MEI_02.replace("model_type: MEI", "model_type: KANNALA_BRANDT"), "model_type 'KANNALA_BRANDT'"),
        ("a.yaml", MEI_02.replace("   k2:", "   kk2:"), r"a.yaml: missing field distortion_parameters.k2"),
        ("a.yaml", re.sub(r"projection_parameters:.*", "", MEI_02, flags=re.S), "missing field projection_parameters"),
        ("a.yaml", MEI_02.replace("   xi: 2.213404750785489", "   xi: .nan"), r"mirror_parameters.xi is not finite"),
        ("a.yaml", MEI_02.replace("   xi: 2.213404750785489", "   xi: two"), r"mirror_parameters.xi is not a number"),
        ("a.yaml", MEI_02.replace("   xi: 2.213404750785489", "   xi: -1.0"), r"xi must be >= 0"),
        ("a.yaml", MEI_02.replace("image_width: 1400", "image_width: 0"), r"image_width, image_height must be"),
        ("a.yaml", "%YAML:1.0\n---\nK: [1, 2\n", r"a.yaml: corrupt or unknown calibration file"),
        ("a.yaml", bytes(range(256)) * 4, r"a.yaml: not a text calibration file"),
        ("a.yaml", "\n\n", "is empty"),
        ("a.json", '{"intrinsic": {"k1": 339.7', r"a.json: corrupt JSON"),
        ("a.json", json.dumps(_woodscape(model="opencv_fisheye")), r"intrinsic.model 'opencv_fisheye' is not supp"),
        ("a.json", json.dumps(_woodscape(poly_order=6)), r"poly_order must be 4"),
        ("a.json", json.dumps({"intrinsic": {"model": "radial_poly", "k1": 1.0}}), r"missing field intrinsic.k2"),
        ("a.json", json.dumps(_woodscape(k3=float("nan"))), r"a.json: field intrinsic.k3 is not finite"),
        ("a.json", json.dumps(_woodscape(k1="339.749")), r"field intrinsic.k1 must be a number"),
        ("a.json", json.dumps(_woodscape(k1=-339.749)), r"intrinsic.k1 \(the focal length, px / rad\) must be > 0"),
        ("a.json", json.dumps(_woodscape(width=1280.5)), r"intrinsic.width, height must be"),
        ("a.txt", "kb:0.1,0.2\n", r"a.txt: lens 'kb:0.1,0.2': kb takes 4"),
        ("a.txt", "unified:0.6\n", r"a.txt: the lens spec 'unified:0.6' needs the image size"),
    ],
)
def test_bad_calibration_files(tmp_path, name, text, message):
    path = _write(tmp_path, name, text)
    with pytest.raises(ValueError, match=message) as err:
        read_calibration(path)
    assert str(path) in str(err.value)


def test_bad_calibrations_other(tmp_path):
    with pytest.raises(FileNotFoundError, match="nor is it a lens spec"):
        read_calibration(tmp_path / "missing.yaml")
    with pytest.raises(ValueError, match=r"^lens 'kb:1': kb takes 4"):
        read_calibration("kb:1", image_size=(64, 64))
    with pytest.raises(ValueError, match="folds at theta"):
        read_calibration("kb:-0.3,0,0,0", image_size=(64, 64))
    # Size mismatches: a size given for a file that has another; an image of another size than the camera's.
    mei = _write(tmp_path, "image_02.yaml", MEI_02)
    with pytest.raises(
        ValueError, match=r"image_02.yaml: the calibration is for 1400x1400 px, image_size says 700x700"
    ):
        read_calibration(mei, image_size=(700, 700))
    cam = read_calibration(mei)
    with pytest.raises(ValueError, match=r"calibrated for 1400x1400 px: expected \(1400, 1400\[, C\]\)"):
        remap_to_radial(np.zeros((700, 700, 3), np.float32), cam)
    with pytest.raises(ValueError, match="the mask has shape"):
        remap_to_radial(np.zeros((1400, 1400)), cam, mask=np.ones((2, 2), bool))
    # An OpenCV file with the pinhole model's five coefficients, and a camera matrix that is none.
    path = str(tmp_path / "pinhole.yaml")
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.array([[200.0, 0, 100], [0, 200, 100], [0, 0, 1]]))
    fs.write("D", np.zeros(5))
    fs.release()
    with pytest.raises(ValueError, match=r"pinhole.yaml: distortion coefficients D: .*pinhole model"):
        read_calibration(path)
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.array([[200.0, 0, 100], [5, 200, 100], [0, 0, 1]]))
    fs.write("D", np.zeros(4))
    fs.release()
    with pytest.raises(ValueError, match=r"pinhole.yaml: K is not a camera matrix"):
        read_calibration(path)
    # Cameras that are none.
    with pytest.raises(ValueError, match="tangential terms"):
        Camera(dj.KannalaBrandt(), 100.0, (50.0, 50.0), (100, 100), tangential=(0.01, 0.0))
    with pytest.raises(ValueError, match="focal length must be > 0"):
        Camera(dj.KannalaBrandt(), 0.0, (50.0, 50.0))
    with pytest.raises(ValueError, match="not finite"):
        Camera(dj.KannalaBrandt(), 100.0, (float("nan"), 50.0))
    with pytest.raises(ValueError, match="k1 must be finite"):
        Camera(dj.KannalaBrandt(float("inf")), 100.0, (50.0, 50.0))


def test_unproject_outside_the_lens_is_nan(tmp_path):
    cam = _woodscape_camera(tmp_path)
    far = cam.centre_xy[0] + cam.focal_px * cam.lens.max_radius() * 1.01
    rays = cam.unproject([[far, cam.centre_xy[1]], [np.nan, 3.0], list(cam.centre_xy)])
    assert np.all(np.isnan(rays[:2])) and np.allclose(rays[2], [0, 0, 1])
    folding = Camera(dj.ThetaPolynomial(-0.3), 100.0, (50.0, 50.0), (100, 100))
    r_max = folding.lens.max_radius()
    rays = folding.unproject([[50 + 100 * r_max * 0.999, 50.0], [50 + 100 * r_max * 1.001, 50.0]])
    assert np.all(np.isfinite(rays[0])) and np.all(np.isnan(rays[1]))
