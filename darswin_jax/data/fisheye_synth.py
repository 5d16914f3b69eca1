"""Native fisheye folders rendered from the built-in scenes through a published calibration
(`python -m darswin_jax.data fisheye-folder`, docs/data.md#fisheye-folders-from-the-built-in-scenes).

Each image is a built-in scene's equirectangular panorama (the procedural generator's public `scene_of` and
`render_panorama`, the classic scene style unless told: RGB and the exact ray distance) seen through the camera:
every pixel's ray (`Camera.unproject`,
non-radial terms included) is looked up in the panorama, RGB bilinear and depth nearest (never blended). Pixels
without a ray or past the camera's own field of view are black with no depth. The folder is written in the
camera's own formats: KITTI-360's MEI YAML (`%YAML:1.0`) and 16-bit depth PNGs at 256 per metre, WoodScape's JSON
per image and depth in metres (.npy), OpenCV's YAML (K, D, image size) and 16-bit millimetre PNGs.

The calibrations (values copied digit for digit):
- kitti360-02 / kitti360-03: KITTI-360's `calibration/image_02.yaml` and `image_03.yaml` (camodocal MEI,
  1400 x 1400), as public KITTI-360 loaders reproduce them identically (e.g. Depth Any Camera's; the archive is
  not in a public repository; the same values as tests/test_camera.py); the dataset states about 185°.
- woodscape-fv: WoodScape's front camera, `scripts/calibration/front.json` of github.com/valeoai/WoodScape (commit
  2bf2161; radial_poly, 1280 x 966; 190° horizontal field of view per the WoodScape paper).
- opencv:FILE: that OpenCV fisheye file; kb:K1,K2,K3,K4: that lens, centred, its 175° circle inscribed in
  --image-size, written as an OpenCV file; unified:XI likewise, written as MEI (ξ, no polynomial).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np

from darswin_jax import lens as lens_mod
from darswin_jax._atomic import atomic_path
from darswin_jax.camera import Camera, read_calibration
from darswin_jax.lens import KannalaBrandt, ThetaPolynomial, UnifiedLens, UnifiedPolynomial

__all__ = ["BUILTIN_CAMERAS", "KB_CALIBRATIONS", "builtin_camera", "write_calibration", "write_fisheye_folder"]

# KITTI-360 calibration/image_02.yaml and image_03.yaml (camodocal MEI), 1400 x 1400.
_KITTI360 = {
    "image_02": dict(
        xi=2.2134047507854890e00, k1=1.6798235660113681e-02, k2=1.6548773243373522e00,
        p1=4.2223943394772046e-04, p2=4.2462134260997584e-04,
        gamma1=1.3363220825849971e03, gamma2=1.3357883350012958e03,
        u0=7.1694323510126321e02, v0=7.0576498308221585e02,
    ),
    "image_03": dict(
        xi=2.5535139132482758e00, k1=4.9370396274089505e-02, k2=4.5068455478645308e00,
        p1=1.3477698472982495e-03, p2=-7.0340482615055284e-04,
        gamma1=1.4854388981875156e03, gamma2=1.4849477411748708e03,
        u0=6.9888316784030962e02, v0=6.9814541887723055e02,
    ),
}  # fmt: skip
# WoodScape scripts/calibration/front.json (the extrinsic is kept as published; nothing here reads it).
_WOODSCAPE_FV = {
    "extrinsic": {
        "quaternion": [0.5941767906169857, -0.5878843193897473, 0.3873184109007999, -0.3890121040340926],
        "translation": [3.7484, 0.0, 0.6601699999999999],
    },
    "intrinsic": {
        "aspect_ratio": 1.0, "cx_offset": 3.942, "cy_offset": -3.093, "height": 966.0, "k1": 339.749,
        "k2": -31.988, "k3": 48.275, "k4": -7.201, "model": "radial_poly", "poly_order": 4, "width": 1280.0,
    },
    "name": "FV",
}  # fmt: skip
# name: (format written, the camera's own field of view in degrees, depth file type, 16-bit PNG units per metre)
BUILTIN_CAMERAS = {
    "kitti360-02": ("mei", 185.0, ".png", 256.0),
    "kitti360-03": ("mei", 185.0, ".png", 256.0),
    "woodscape-fv": ("woodscape", 190.0, ".npy", None),
}
# Published Kannala-Brandt calibrations (OpenCV fisheye D), as docs/results/lens_zero_shot/README.md sources them.
KB_CALIBRATIONS = {
    "tum-vi-cam0": "kb:0.0034823894022493434,0.0007150348452162257,-0.0020532361418706202,0.00020293673591811182",
    "t265-cam0": "kb:-0.003269003229949738,0.05405258144204682,-0.05159409563898941,0.010749180190267004",
    "uzh-fpv-cam0": "kb:-0.013721808247486035,0.020727425669427896,-0.012786476702685545,0.0025242267320687625",
}
# Other cameras (opencv:FILE, a lens spec) write OpenCV YAML and 16-bit millimetre PNGs (the folder default).
_OTHER = ("opencv", None, ".png", None)
SPARSE_PATTERNS = ("random", "lines")


def _mei_camera(name: str) -> Camera:
    c = _KITTI360[name]
    focal = (c["gamma1"] + c["gamma2"]) / 2
    return Camera(
        UnifiedPolynomial(c["xi"], c["k1"], c["k2"]), focal, (c["u0"], c["v0"]), (1400, 1400),
        scale_xy=(c["gamma1"] / focal, c["gamma2"] / focal), tangential=(c["p1"], c["p2"]), source="MEI", name=name,
    )  # fmt: skip


def builtin_camera(spec: str, *, image_size=None) -> tuple[Camera, tuple]:
    """`--camera` → (Camera, (format, camera FOV deg or None, depth suffix, PNG depth scale or None))."""
    if spec in ("kitti360-02", "kitti360-03"):
        return _mei_camera("image_" + spec[-2:]), BUILTIN_CAMERAS[spec]
    if spec == "woodscape-fv":
        path_free = dict(_WOODSCAPE_FV["intrinsic"])
        k = [path_free[f"k{i}"] for i in range(1, 5)]
        curve, focal = ThetaPolynomial.from_woodscape(*k)
        w, h = int(path_free["width"]), int(path_free["height"])
        centre = (w / 2 + path_free["cx_offset"] - 0.5, h / 2 + path_free["cy_offset"] - 0.5)
        camera = Camera(curve, focal, centre, (w, h), scale_xy=(1.0, path_free["aspect_ratio"]), source="WoodScape",
                        name="FV")  # fmt: skip
        return camera, BUILTIN_CAMERAS[spec]
    if spec.startswith("opencv:"):
        camera = read_calibration(spec[len("opencv:") :], image_size=image_size)
        if camera.image_size is None:
            raise ValueError(f"{spec[len('opencv:') :]} gives no image size: pass --image-size W H")
        return camera, _OTHER
    size = image_size if image_size is not None else (640, 640)
    try:
        camera = read_calibration(spec, image_size=size)
    except FileNotFoundError:
        raise ValueError(
            f"unknown --camera {spec!r}: kitti360-02, kitti360-03, woodscape-fv, opencv:FILE or a lens spec "
            f"({lens_mod.DEFAULT_FOV_DEG:g}° inscribed), e.g. kb:0.0035,0.0007,-0.002,0.0002"
        ) from None
    if isinstance(camera.lens, UnifiedLens):  # the unified lens is MEI without its polynomial: written as MEI
        curve = UnifiedPolynomial(camera.lens.xi, 0.0, 0.0)
        camera = dataclasses.replace(camera, lens=curve, source="MEI", name=f"unified-{camera.lens.xi:g}")
        return camera, ("mei", None, ".png", None)
    return camera, _OTHER


# ---------------------------------------------------------------------------------------------------------------------
def write_calibration(camera: Camera, path: str | os.PathLike, fmt: str, *, name: str = "") -> Path:
    """Write `camera` as a calibration file in `fmt`: "mei" (camodocal's YAML with its %YAML:1.0 header, as
    KITTI-360 ships it), "woodscape" (WoodScape's JSON) or "opencv" (cv2.FileStorage YAML: K, D, image_width,
    image_height). Atomic. ValueError when the camera has terms the format cannot hold."""
    path = Path(path)
    width, height = camera._need_size("write_calibration")
    f, (sx, sy), (cx, cy) = camera.focal_px, camera.scale_xy, camera.centre_xy
    curve = camera.lens
    if camera.skew and fmt != "opencv":
        raise ValueError(f"the {fmt} format has no skew term")
    if any(camera.tangential) and fmt != "mei":
        raise ValueError(f"the {fmt} format has no tangential terms")
    if fmt == "mei":
        if not isinstance(curve, UnifiedPolynomial):
            raise ValueError(f"MEI holds a UnifiedPolynomial lens, not {curve!r}")
        p1, p2 = camera.tangential
        values = [("k1", curve.k1), ("k2", curve.k2), ("p1", p1), ("p2", p2)]
        proj = [("gamma1", f * sx), ("gamma2", f * sy), ("u0", cx), ("v0", cy)]
        text = (
            "%YAML:1.0\n---\nmodel_type: MEI\n"
            f"camera_name: {name or camera.name or 'camera'}\nimage_width: {width}\nimage_height: {height}\n"
            f"mirror_parameters:\n   xi: {curve.xi:.16e}\ndistortion_parameters:\n"
            + "".join(f"   {k}: {v:.16e}\n" for k, v in values)
            + "projection_parameters:\n"
            + "".join(f"   {k}: {v:.16e}\n" for k, v in proj)
        )
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    elif fmt == "woodscape":
        if not isinstance(curve, ThetaPolynomial):
            raise ValueError(f"WoodScape's radial_poly holds a ThetaPolynomial lens, not {curve!r}")
        k1 = f * sx  # ρ in px along x; the aspect ratio scales y
        intrinsic = {
            "aspect_ratio": sy / sx, "cx_offset": cx - width / 2 + 0.5, "cy_offset": cy - height / 2 + 0.5,
            "height": float(height), "k1": k1, "k2": curve.a2 * k1, "k3": curve.a3 * k1, "k4": curve.a4 * k1,
            "model": "radial_poly", "poly_order": 4, "width": float(width),
        }  # fmt: skip
        data = {"extrinsic": _WOODSCAPE_FV["extrinsic"], "intrinsic": intrinsic, "name": name or camera.name}
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(data, indent=4) + "\n")
    elif fmt == "opencv":
        if not isinstance(curve, KannalaBrandt):
            raise ValueError(f"OpenCV's fisheye model holds a KannalaBrandt lens, not {curve!r}")
        k_mat = np.array([[f * sx, f * camera.skew, cx], [0.0, f * sy, cy], [0.0, 0.0, 1.0]])
        with atomic_path(path) as tmp:
            fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
            fs.write("K", k_mat)
            fs.write("D", np.array(curve.coeffs(), np.float64).reshape(4, 1))
            fs.write("image_width", int(width))
            fs.write("image_height", int(height))
            fs.release()
    else:
        raise ValueError(f"unknown calibration format {fmt!r} (mei, woodscape, opencv)")
    return path


def _as_opencv_camera(camera: Camera) -> Camera:
    """A lens spec's camera (KannalaBrandt) as an OpenCV file writes it; other lens families have no such file."""
    if not isinstance(camera.lens, KannalaBrandt):
        raise ValueError(
            f"a --camera lens spec must be a Kannala-Brandt lens (kb:K1,K2,K3,K4, written as an OpenCV calibration) "
            f"or unified:XI (written as MEI), got {camera.lens!r}"
        )
    return camera


def camera_image(camera: Camera, pano_rgb, pano_depth, *, yaw_deg: float = 0.0, fov_deg: float | None = None):
    """The image `camera` takes at the centre of a panorama, looking at its horizon (yaw about the vertical): RGB
    (H, W, 3) uint8 (bilinear), depth (H, W) float32 metres along the ray (the nearest panorama pixel's, 0 where
    the pixel has no ray or lies past `fov_deg`), and the pixels' unit rays (H, W, 3) in the camera frame."""
    from darswin_jax.data.fisheye import panorama_lookup

    width, height = camera._need_size("camera_image")
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    rays = camera.unproject(np.stack([u, v], -1))
    ok = np.all(np.isfinite(rays), axis=-1)
    if fov_deg is not None:
        ok &= np.arccos(np.clip(np.nan_to_num(rays[..., 2]), -1, 1)) <= math.radians(fov_deg) / 2
    r = np.where(ok[..., None], rays, np.array([0.0, 0.0, 1.0]))
    # camera frame (x right, y down, z forward) → panorama frame (x right, y up, forward −z)
    x, y, z = r[..., 0], -r[..., 1], -r[..., 2]
    pu = 0.5 * (1.0 + np.arctan2(x, -z) / np.pi) + yaw_deg / 360.0
    pv = np.arccos(np.clip(y, -1.0, 1.0)) / np.pi
    rgb = panorama_lookup(pano_rgb.astype(np.float32), pu, pv, order=1)
    depth = panorama_lookup(pano_depth.astype(np.float32), pu, pv, order=0)
    rgb = np.where(ok[..., None], np.clip(np.round(rgb), 0, 255), 0).astype(np.uint8)
    depth = np.where(ok & np.isfinite(depth), depth, 0.0).astype(np.float32)
    return rgb, depth, np.where(ok[..., None], rays, np.nan)


def sparsify(depth: np.ndarray, rays: np.ndarray, fraction: float, pattern: str, rng) -> np.ndarray:
    """Keep `fraction` of the measured pixels: "random" (each pixel kept with that probability) or "lines" (rings of
    constant elevation, as a spinning LiDAR's beams: a band of `fraction` of every degree of elevation)."""
    if pattern == "random":
        keep = rng.random(depth.shape) < fraction
    elif pattern == "lines":
        elevation = np.degrees(np.arcsin(np.clip(np.nan_to_num(-rays[..., 1]), -1, 1)))
        keep = np.mod(elevation, 1.0) < fraction
    else:
        raise ValueError(f"sparse pattern must be one of {SPARSE_PATTERNS}, got {pattern!r}")
    return np.where(keep, depth, 0.0).astype(np.float32)


def write_fisheye_folder(
    camera_spec: str,
    out: str | os.PathLike,
    *,
    count: int = 20,
    seed: int = 0,
    sparse: float | None = None,
    sparse_pattern: str = "random",
    scale: float = 1.0,
    image_size=None,
    panorama_height: int = 512,
    calib_per_image: bool | None = None,
    style: str = "classic",
    progress: bool = True,
) -> dict:
    """Render `count` built-in scenes of `style` (scene seed `seed`) through `camera_spec` (`builtin_camera`) into a
    native fisheye folder at `out` (module docstring): images/, depth/, the calibration (one per image for WoodScape,
    as it ships; `calib_per_image` forces either), folder.json. `scale` resizes the camera (its calibration is
    written for the resized image); `sparse` keeps that fraction of the depth pixels (`sparsify`). Each image looks
    at the horizon at a yaw drawn from (seed, image). → a summary dict."""
    from darswin_jax._progress import Progress
    from darswin_jax.data.procedural import SCENE_STYLES, render_panorama, scene_of

    if style not in SCENE_STYLES:
        raise ValueError(f"unknown scene style {style!r}: choose one of {', '.join(SCENE_STYLES)}")
    if not isinstance(count, int) or count < 1:
        raise ValueError(f"--count must be a positive integer, got {count!r}")
    if sparse is not None and not 0 < sparse <= 1:
        raise ValueError(f"--sparse is the fraction of depth pixels kept, in (0, 1], got {sparse}")
    if not (scale > 0 and math.isfinite(scale)):
        raise ValueError(f"--scale must be > 0, got {scale}")
    if sparse_pattern not in SPARSE_PATTERNS:
        raise ValueError(f"sparse pattern must be one of {SPARSE_PATTERNS}, got {sparse_pattern!r}")
    camera, (fmt, cam_fov, depth_ext, depth_scale) = builtin_camera(camera_spec, image_size=image_size)
    if fmt == "opencv":
        camera = _as_opencv_camera(camera)
    if scale != 1.0:
        w, h = camera.image_size
        camera = camera.resized((max(8, round(w * scale)), max(8, round(h * scale))))
    per_image = fmt == "woodscape" if calib_per_image is None else bool(calib_per_image)
    calib_ext = ".json" if fmt == "woodscape" else ".yaml"
    out = Path(out)
    for sub in ("images", "depth") + (("calib",) if per_image else ()):
        (out / sub).mkdir(parents=True, exist_ok=True)
    settings = {}
    if depth_ext == ".png" and depth_scale is not None:
        settings["depth_scale"] = depth_scale
    if cam_fov is not None:
        settings["fov_deg"] = cam_fov
    with atomic_path(out / "folder.json") as tmp:
        tmp.write_text(json.dumps(settings, indent=1) + "\n")
    if not per_image:
        write_calibration(camera, out / f"calib{calib_ext}", fmt)
    scale_png = depth_scale if depth_scale is not None else 1000.0
    bar = Progress(count, desc=f"rendering {camera_spec}", unit="image", disable=not progress)
    kept = measured = 0
    for i in range(count):
        name = f"{i:06d}"
        rng = np.random.default_rng([seed, i, 7])
        pano_rgb, pano_depth = render_panorama(scene_of(style, (seed, i)), panorama_height)
        rgb, depth, rays = camera_image(camera, pano_rgb, pano_depth, yaw_deg=float(rng.uniform(0, 360)),
                                        fov_deg=cam_fov)  # fmt: skip
        measured += int((depth > 0).sum())
        if sparse is not None:
            depth = sparsify(depth, rays, sparse, sparse_pattern, rng)
        kept += int((depth > 0).sum())
        with atomic_path(out / "images" / f"{name}.png") as tmp:
            cv2.imwrite(str(tmp), rgb[..., ::-1])
        with atomic_path(out / "depth" / f"{name}{depth_ext}") as tmp:
            if depth_ext == ".npy":
                np.save(tmp, depth)
            else:
                # 0 = no measurement; beyond the 16-bit range is unmeasurable too.
                raw = np.round(depth.astype(np.float64) * scale_png)
                cv2.imwrite(str(tmp), np.where(raw <= 65535, raw, 0).astype(np.uint16))
        if per_image:
            write_calibration(camera, out / "calib" / f"{name}{calib_ext}", fmt)
        bar.update(1)
    bar.close()
    return {
        "out": str(out),
        "camera": camera_spec,
        "images": count,
        "image_size": list(camera.image_size),
        "calibration": f"calib/NAME{calib_ext}" if per_image else f"calib{calib_ext}",
        "depth": f"depth/NAME{depth_ext}" + (f" ({scale_png:g} per metre)" if depth_ext == ".png" else " (metres)"),
        "depth_fraction_kept": round(kept / max(measured, 1), 4),
    }
