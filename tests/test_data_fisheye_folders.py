"""Native fisheye folders (darswin_jax.data.fisheye_folders): each image read through its own calibration into the
model's view, against the formats' projection equations written out here, brute-force nearest measurements, and
every bad input."""

import json
import math
import pathlib
import warnings

import cv2
import numpy as np
import pytest

from darswin_jax import data
from darswin_jax.data.fisheye_folders import (
    FisheyeFolderSource,
    is_fisheye_folder,
    native_batches,
    nearest_measurement,
    read_folder_depth,
)

FOV = 175.0
# A small MEI camera with KITTI-360 image_02's lens (ξ, k1, k2, p1, p2) and its focal lengths scaled by 1/10.
MEI = dict(
    xi=2.2134047507854890, k1=1.6798235660113681e-02, k2=1.6548773243373522, p1=4.2223943394772046e-04,
    p2=4.2462134260997584e-04, gamma1=133.6322, gamma2=133.5788, u0=71.2, v0=70.1, width=140, height=140,
)  # fmt: skip
# WoodScape's front camera (front.json) at 1/10 of its size, an aspect ratio made unequal to exercise it.
WOODSCAPE = dict(aspect_ratio=1.03, cx_offset=0.394, cy_offset=-0.309, height=97.0, k1=33.9749, k2=-3.1988, k3=4.8275,
                 k4=-0.7201, model="radial_poly", poly_order=4, width=128.0)  # fmt: skip
# An OpenCV fisheye K and D (TUM VI cam0's D), no image size: the image's own is taken.
OPENCV = dict(fx=38.0, fy=38.4, cx=50.3, cy=47.6, D=(0.0034823894, 0.00071503484, -0.0020532361, 0.00020293673))


def mei_yaml(c, **drop):
    lines = ["%YAML:1.0", "---", "model_type: MEI", "camera_name: cam", f"image_width: {c['width']}"]
    lines += [f"image_height: {c['height']}", "mirror_parameters:", f"   xi: {c['xi']!r}", "distortion_parameters:"]
    lines += [f"   {k}: {c[k]!r}" for k in ("k1", "k2", "p1", "p2")] + ["projection_parameters:"]
    lines += [f"   {k}: {c[k]!r}" for k in ("gamma1", "gamma2", "u0", "v0")]
    return "\n".join(line for line in lines if line.strip().split(":")[0] not in drop) + "\n"


def opencv_yaml(c):
    k = f"[{c['fx']}, 0., {c['cx']}, 0., {c['fy']}, {c['cy']}, 0., 0., 1.]"
    d = ", ".join(map(repr, c["D"]))
    return (
        f"%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: {k}\n"
        f"D: !!opencv-matrix\n   rows: 4\n   cols: 1\n   dt: d\n   data: [{d}]\n"
    )


# --- the formats' projections, written out independently -------------------------------------------------------------
def mei_project(rays, c):
    """camodocal's spaceToPlane: z = P_z + ξ|P|, p = P_xy / z, + k1 ρ² + k2 ρ⁴ radial and p1, p2 tangential."""
    z = rays[..., 2] + c["xi"] * np.linalg.norm(rays, axis=-1)
    mx, my = rays[..., 0] / z, rays[..., 1] / z
    r2 = mx * mx + my * my
    rad = c["k1"] * r2 + c["k2"] * r2 * r2
    dx = mx * rad + 2 * c["p1"] * mx * my + c["p2"] * (r2 + 2 * mx * mx)
    dy = my * rad + c["p1"] * (r2 + 2 * my * my) + 2 * c["p2"] * mx * my
    return np.stack([c["gamma1"] * (mx + dx) + c["u0"], c["gamma2"] * (my + dy) + c["v0"]], -1)


def mei_radial(theta, c):
    m = np.sin(theta) / (np.cos(theta) + c["xi"])
    return m * (1 + c["k1"] * m**2 + c["k2"] * m**4)


def woodscape_project(rays, c):
    """WoodScape's calibration_readme: ρ = k1 θ + ... + k4 θ⁴, u = ρ x/χ + cx_offset + W/2 − 0.5, v = ρ y/χ · aspect
    + cy_offset + H/2 − 0.5."""
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    chi = np.hypot(x, y)
    t = np.arctan2(chi, z)
    rho = c["k1"] * t + c["k2"] * t**2 + c["k3"] * t**3 + c["k4"] * t**4
    chi = np.where(chi > 0, chi, 1.0)
    u = rho * x / chi + c["cx_offset"] + c["width"] / 2 - 0.5
    v = rho * y / chi * c["aspect_ratio"] + c["cy_offset"] + c["height"] / 2 - 0.5
    return np.stack([u, v], -1)


def woodscape_radial(theta, c):
    return theta + sum(c[f"k{i}"] / c["k1"] * theta**i for i in (2, 3, 4))


def opencv_project(rays, c):
    """cv2.fisheye: θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), (u, v) = (fx θ_d x/χ + cx, fy θ_d y/χ + cy)."""
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    chi = np.hypot(x, y)
    t = np.arctan2(chi, z)
    td = t * (1 + sum(k * t ** (2 * i + 2) for i, k in enumerate(c["D"])))
    chi = np.where(chi > 0, chi, 1.0)
    return np.stack([c["fx"] * td * x / chi + c["cx"], c["fy"] * td * y / chi + c["cy"]], -1)


def opencv_radial(theta, c):
    return theta * (1 + sum(k * theta ** (2 * i + 2) for i, k in enumerate(c["D"])))


def model_rays(radial, c, size, fov=FOV):
    """Each model pixel's ray: normalised radius ρ = |(u, v)| (corner centres at ±1) is r(θ) / r(FOV/2), θ by
    bisection on the radial curve (increasing over the FOV); the azimuth is the pixel's."""
    t = np.linspace(-1, 1, size)
    v, u = np.meshgrid(t, t, indexing="ij")
    rho = np.hypot(u, v)
    target = np.minimum(rho, 1) * radial(np.radians(fov) / 2, c)
    lo, hi = np.zeros_like(rho), np.full_like(rho, np.radians(fov) / 2)
    for _ in range(60):
        mid = (lo + hi) / 2
        below = radial(mid, c) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    theta = (lo + hi) / 2
    phi = np.arctan2(v, u)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    return rays, rho <= 1


# --- folder builders --------------------------------------------------------------------------------------------------
def write_folder(root, images, *, calib=None, per_image=None, settings=None):
    """images: {name: (rgb uint8, depth float m or a ready uint16 PNG array, depth suffix)}; calib: (suffix, text) for
    the folder; per_image: {name: (suffix, text)}."""
    root = pathlib.Path(root)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    for name, (rgb, depth, ext) in images.items():
        cv2.imwrite(str(root / "images" / f"{name}.png"), rgb[..., ::-1])
        if ext == ".npy":
            np.save(root / "depth" / f"{name}.npy", depth)
        else:
            cv2.imwrite(str(root / "depth" / f"{name}{ext}"), depth)
    if calib is not None:
        (root / f"calib{calib[0]}").write_text(calib[1])
    if per_image:
        (root / "calib").mkdir()
        for name, (ext, text) in per_image.items():
            (root / "calib" / f"{name}{ext}").write_text(text)
    if settings is not None:
        (root / "folder.json").write_text(json.dumps(settings))
    return root


def gradient_pair(width, height, seed=0):
    """RGB noise and depth g(u, v) = 1 + u / W + 2 v / H m: a smooth function of the pixel."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (1 + u / width + 2 * v / height).astype(np.float32)


def open_folder(root, tmp_path, **kw):
    return FisheyeFolderSource(root, cache=tmp_path / "cache", progress=False, **kw)


CASES = {
    "mei": (MEI, mei_project, mei_radial, lambda: (".yaml", mei_yaml(MEI)), None, (140, 140)),
    "woodscape": (WOODSCAPE, woodscape_project, woodscape_radial, None,
                  lambda: (".json", json.dumps({"intrinsic": WOODSCAPE, "name": "FV"})), (128, 97)),
    "opencv-k-d-only": (OPENCV, opencv_project, opencv_radial, lambda: (".yaml", opencv_yaml(OPENCV)), None, (100, 96)),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_folder_read_back_sees_each_ray_where_the_camera_says(case, tmp_path):
    c, project, radial, folder_calib, image_calib, (width, height) = CASES[case]
    names = ["a", "b", "c"]
    images = {n: (*gradient_pair(width, height, i), ".npy") for i, n in enumerate(names)}
    root = write_folder(
        tmp_path / "f", images, calib=folder_calib() if folder_calib else None,
        per_image={n: image_calib() for n in names} if image_calib else None,
    )  # fmt: skip
    assert is_fisheye_folder(root)
    src = open_folder(root, tmp_path)
    assert src.names == names and src.camera(0).image_size == (width, height)
    size = 32
    rgb, depth, mask, curve = src.sample(0, size=size)
    rays, inside = model_rays(radial, c, size)
    uv = project(rays, c)
    in_image = (uv[..., 0] >= -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < height - 0.5)
    expect_mask = inside & in_image
    # The mask is the circle inside the sensor (a pixel whose ray lands within 1e-6 px of the sensor edge aside).
    edge = (np.abs(uv + 0.5) < 1e-6).any(-1) | (np.abs(uv - [width - 0.5, height - 0.5]) < 1e-6).any(-1)
    assert np.array_equal(mask[~edge], expect_mask[~edge]) and expect_mask.mean() > 0.3
    # Depth: the pixel nearest to the projected ray (|∇g| · √2/2 px at most away from g at the ray).
    expected = 1 + uv[..., 0] / width + 2 * uv[..., 1] / height
    slope = math.hypot(1 / width, 2 / height)
    assert np.abs(depth[mask] - expected[mask]).max() <= slope * math.sqrt(0.5) + 1e-5
    assert np.all(depth[~mask] == 0) and np.all(rgb[~mask] == 0)
    assert type(curve).__name__ == {"mei": "UnifiedPolynomial", "woodscape": "ThetaPolynomial"}.get(
        case, "KannalaBrandt"
    )


def test_nearest_measurement_against_brute_force():
    rng = np.random.default_rng(3)
    depth = np.where(rng.random((40, 50)) < 0.05, rng.uniform(0.5, 9, (40, 50)), 0).astype(np.float32)
    uv = rng.uniform(-2, 52, (300, 2))
    ok = rng.random(300) < 0.9
    radius = 4.3
    got = nearest_measurement(depth, uv, radius, ok)
    rows, cols = np.nonzero(depth > 0)
    for i in range(len(uv)):
        d2 = (cols - uv[i, 0]) ** 2 + (rows - uv[i, 1]) ** 2
        near = d2 <= radius * radius
        if not ok[i] or not near.any():
            assert got[i] == 0
            continue
        best = d2[near].min()
        # The value at (one of) the nearest measured pixel(s): ties may go either way.
        assert got[i] in depth[rows, cols][near & (d2 == best)]


def test_sparse_depth_comes_through_with_no_value_that_was_not_measured(tmp_path):
    rng = np.random.default_rng(0)
    width, height = 200, 180
    dense = rng.uniform(0.5, 7.5, (height, width)).astype(np.float32)
    sparse = np.where(rng.random((height, width)) < 0.04, dense, 0).astype(np.float32)
    calib = dict(OPENCV, fx=76.0, fy=76.8, cx=100.2, cy=89.7)
    root = write_folder(tmp_path / "f", {"a": (gradient_pair(width, height)[0], sparse, ".npy")},
                        calib=(".yaml", opencv_yaml(calib)))  # fmt: skip
    (root / "images" / "b.png").write_bytes((root / "images" / "a.png").read_bytes())
    np.save(root / "depth" / "b.npy", sparse)
    src = open_folder(root, tmp_path)
    measured = set(sparse[sparse > 0].tolist())
    # A dense map comes through as its nearest pixels; its mask is every pixel the camera sees.
    _, d_dense, seen = data.render_view(np.zeros((height, width, 3), np.uint8), dense, src.camera(0), size=64)
    assert set(d_dense[seen].tolist()) <= set(dense.ravel().tolist())
    for roll, flip in ((0.0, False), (33.0, True), (90.0, False)):
        _, depth, mask, _ = src.sample(0, size=64, roll_deg=roll, flip=flip)
        assert set(depth[mask].tolist()) <= measured
        # 4 % of the pixels and about 3.7 source px per model pixel: about 0.85 measurements per footprint.
        assert 0.4 < mask.sum() / seen.sum() < 0.8


def test_rotation_and_flip_are_exact_pixel_maps_of_the_view(tmp_path):
    width, height = 140, 140
    images = {n: (*gradient_pair(width, height, i), ".npy") for i, n in enumerate("ab")}
    root = write_folder(tmp_path / "f", images, calib=(".yaml", mei_yaml(MEI)))
    src = open_folder(root, tmp_path)
    base = src.sample(0, size=32)
    turned = src.sample(0, size=32, roll_deg=90.0)
    mirrored = src.sample(0, size=32, flip=True)
    for k in range(3):
        assert np.allclose(turned[k], np.rot90(base[k]), atol=1e-5)
        assert np.allclose(mirrored[k], base[k][:, ::-1], atol=1e-5)


def test_per_image_and_per_folder_calibration(tmp_path):
    width, height = 128, 97
    text = json.dumps({"intrinsic": WOODSCAPE, "name": "FV"})
    images = {n: (*gradient_pair(width, height, i), ".npy") for i, n in enumerate("ab")}
    folder = open_folder(write_folder(tmp_path / "folder", images, calib=(".json", text)), tmp_path)
    each = open_folder(write_folder(tmp_path / "each", images, per_image={n: (".json", text) for n in "ab"}), tmp_path)
    for i in range(2):
        for x, y in zip(folder.sample(i, size=24)[:3], each.sample(i, size=24)[:3], strict=True):
            assert np.array_equal(x, y)
    # A per-image calibration wins over the folder's where both exist.
    other = dict(WOODSCAPE, k1=30.0)
    mixed = write_folder(tmp_path / "mixed", images, calib=(".json", text),
                         per_image={"b": (".json", json.dumps({"intrinsic": other, "name": "other"}))})  # fmt: skip
    src = open_folder(mixed, tmp_path)
    assert src.camera(0).focal_px == WOODSCAPE["k1"] and src.camera(1).focal_px == 30.0
    assert [src.camera_label(i) for i in range(2)] == ["FV", "other"]


def test_depth_png_scale_from_folder_json(tmp_path):
    raw = np.array([[0, 256, 512], [1000, 65535, 1]], np.uint16)
    path = tmp_path / "d.png"
    cv2.imwrite(str(path), raw)
    assert np.array_equal(read_folder_depth(path), raw.astype(np.float32) / 1000)
    assert np.allclose(read_folder_depth(path, 256.0), raw / 256.0)
    rgb = np.zeros((140, 140, 3), np.uint8)
    depth = np.full((140, 140), 3 * 256, np.uint16)
    root = write_folder(tmp_path / "k", {"a": (rgb, depth, ".png"), "b": (rgb, depth, ".png")},
                        calib=(".yaml", mei_yaml(MEI)), settings={"depth_scale": 256})  # fmt: skip
    src = open_folder(root, tmp_path)
    assert np.all(src.load(0)[1] == 3.0)
    _, d, m, _ = src.sample(0, size=16)
    assert m.any() and np.all(d[m] == 3.0)


def bad_folder(tmp_path, problem):
    """A folder of three images (per-image MEI calibrations) whose image "b" has `problem`."""
    w, h = MEI["width"], MEI["height"]
    images = {n: (*gradient_pair(w, h, i), ".npy") for i, n in enumerate("abc")}
    per_image = {n: (".yaml", mei_yaml(MEI)) for n in "abc"}
    root = write_folder(tmp_path / "bad", images, per_image=per_image)
    calib, depth = root / "calib" / "b.yaml", root / "depth" / "b.npy"
    if problem == "unknown format":
        calib.write_text("%YAML:1.0\n---\nfoo: 1\n")
    elif problem == "missing field":
        calib.write_text(mei_yaml(MEI, k2=None))
    elif problem == "calibration size":
        calib.write_text(mei_yaml(dict(MEI, width=280, height=280)))
    elif problem == "depth size":
        np.save(depth, np.ones((70, 70), np.float32))
    elif problem == "lens folds":
        calib.write_text(mei_yaml(dict(MEI, k2=-40.0)))
    elif problem == "8-bit depth png":
        depth.unlink()
        cv2.imwrite(str(root / "depth" / "b.png"), np.ones((h, w), np.uint8))
    elif problem == "no depth":
        depth.unlink()
    elif problem == "corrupt image":
        (root / "images" / "b.png").write_bytes(b"not a png")
    return root, {"unknown format": (calib, "unknown calibration format"),
                  "missing field": (calib, "missing field distortion_parameters.k2"),
                  "calibration size": (calib, "calibration is for 280x280 px"),
                  "depth size": (depth, "size mismatch"), "lens folds": (calib, "folds"),
                  "8-bit depth png": (root / "depth" / "b.png", "16-bit"), "no depth": ("b.png", "no depth file"),
                  "corrupt image": (root / "images" / "b.png", "cannot decode")}[problem]  # fmt: skip


PROBLEMS = ("unknown format", "missing field", "calibration size", "depth size", "lens folds", "8-bit depth png",
            "no depth", "corrupt image")  # fmt: skip


@pytest.mark.parametrize("problem", PROBLEMS)
def test_bad_input_is_one_error_naming_the_file_or_skipped(problem, tmp_path):
    root, (path, words) = bad_folder(tmp_path, problem)
    with pytest.raises((ValueError, FileNotFoundError)) as info:
        open_folder(root, tmp_path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and words in message, message
    with pytest.warns(UserWarning, match="skipped 1 images"):
        src = open_folder(root, tmp_path, on_error="skip", manifest=tmp_path / "skip.json")
    assert src.names == ["a", "c"] and list(src.skipped) == ["b"] and words in src.skipped["b"]


def test_bad_folder_settings(tmp_path):
    images = {n: (*gradient_pair(140, 140), ".npy") for n in "ab"}
    root = write_folder(tmp_path / "f", images, calib=(".yaml", mei_yaml(MEI)), settings={"depth_scale": -1})
    with pytest.raises(ValueError, match=f"{root / 'folder.json'}: depth_scale must be a positive number"):
        open_folder(root, tmp_path)


def test_loader_batches_hold_one_lens_family_each(tmp_path):
    w, h = MEI["width"], MEI["height"]
    mei = write_folder(tmp_path / "mei", {f"m{i}": (*gradient_pair(w, h, i), ".npy") for i in range(6)},
                       calib=(".yaml", mei_yaml(MEI)))  # fmt: skip
    wood = write_folder(tmp_path / "wood", {f"w{i}": (*gradient_pair(128, 97, i), ".npy") for i in range(6)},
                        calib=(".json", json.dumps({"intrinsic": WOODSCAPE, "name": "FV"})))  # fmt: skip
    src = data.open_source([mei, wood], cache=tmp_path / "cache", progress=False)
    assert isinstance(src, FisheyeFolderSource) and len(src) == 12 and src.names[0] == "mei/m0"
    # Each folder keeps its own split beside others: scoring one folder of a joint run uses no training image.
    alone = data.open_source(mei, cache=tmp_path / "cache", progress=False)
    assert ["mei/" + n for n in alone.splits["test"]] == [n for n in src.splits["test"] if n.startswith("mei/")]
    with pytest.raises(ValueError, match="own cameras"):
        data.Loader(src, batch_size=2, xi_range="medium")
    for rendered_only in ("flip-crescent", "flip-noise"):
        with pytest.raises(ValueError, match=f"augment {rendered_only}: a fisheye folder's"):
            data.Loader(src, batch_size=2, size=16, augment=rendered_only)
    loader = data.Loader(src, batch_size=2, size=16, workers=1, augment="published")
    families = [lens for lens in (src.lens_group(int(i)) for i in src.split_indices("train"))]
    expected = sum(families.count(f) // 2 for f in set(families))
    assert len(loader) == expected
    for b in range(len(loader)):
        batch = loader.make_batch(0, b)
        assert batch["image"].shape == (2, 16, 16, 3) and batch["mask"].any()
        assert type(batch["xi"]).__name__ in ("UnifiedPolynomial", "ThetaPolynomial")
        assert all(np.shape(getattr(batch["xi"], f)) == (2,) for f in batch["xi"].__dataclass_fields__)
    # Deterministic: a fresh loader with the same seed makes the same batches (resume replays them).
    again = data.Loader(src, batch_size=2, size=16, workers=1, augment="published")
    again.set_state(loader.get_state())
    assert all(np.array_equal(loader.make_batch(1, b)["depth"], again.make_batch(1, b)["depth"]) for b in range(2))
    first = next(iter(loader))
    assert np.array_equal(first["image"], loader.make_batch(0, 0)["image"])
    loader.close()
    again.close()
    groups = native_batches(src, "test", batch_size=4, size=16)
    assert set(groups) <= {"mei/cam", "wood/FV"} and all(len(b["index"]) <= 4 for v in groups.values() for b in v)


def test_several_panorama_folders_or_a_mix_are_refused(tmp_path):
    images = {n: (*gradient_pair(140, 140), ".npy") for n in "ab"}
    fish = write_folder(tmp_path / "f", images, calib=(".yaml", mei_yaml(MEI)))
    (tmp_path / "p" / "rgb").mkdir(parents=True)
    (tmp_path / "p" / "depth").mkdir()
    with pytest.raises(FileNotFoundError, match="not a fisheye folder"):
        data.open_source([fish, tmp_path / "p"], cache=tmp_path / "cache")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not is_fisheye_folder(tmp_path / "p")


def test_images_checked_before_are_not_decoded_again(tmp_path, monkeypatch):
    from darswin_jax.data import fisheye_folders

    images = {n: (*gradient_pair(140, 140, i), ".npy") for i, n in enumerate("abc")}
    root = write_folder(tmp_path / "f", images, calib=(".yaml", mei_yaml(MEI)))
    open_folder(root, tmp_path)

    def no_decoding(path):
        raise AssertionError(f"decoded {path}")

    monkeypatch.setattr(fisheye_folders, "read_rgb", no_decoding)
    assert open_folder(root, tmp_path).names == ["a", "b", "c"]
    monkeypatch.undo()
    np.save(root / "depth" / "b.npy", np.ones((70, 70), np.float32))  # a changed file is checked again
    with pytest.raises(ValueError, match=f"size mismatch: {root / 'depth' / 'b.npy'}"):
        open_folder(root, tmp_path)
