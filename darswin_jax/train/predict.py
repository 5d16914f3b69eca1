"""Depth for one's own fisheye photo: centre it, fit its FOV circle to the model's, predict, save PNG and .npy."""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from typing import Any

import cv2
import numpy as np

from darswin_jax import calibration, lens
from darswin_jax._writable import check_writable
from darswin_jax.camera import Camera, lens_spec_text, read_calibration, remap_to_radial
from darswin_jax.models.io import load_run, model_config, require_depth_run
from darswin_jax.rundir import load_run_config, resolve_workdir

__all__ = [
    "ImageCircle",
    "calibrated_view",
    "find_image_circle",
    "predict_photo",
    "prepare_calibrated_photo",
    "predict_onnx",
    "prepare_photo",
    "photo_square",
    "read_photo",
    "save_depth",
]


def read_photo(path: str | os.PathLike) -> np.ndarray:
    """An image file → (H, W, 3) float32 RGB in [0, 1]. Grey images are repeated to 3 channels, alpha is dropped,
    8- and 16-bit images are scaled by their range. FileNotFoundError / ValueError with the reason."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist" if not path.exists() else f"{path} is not a file")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"could not read {path} as an image (expected PNG, JPEG, TIFF, BMP, ...)")
    if raw.dtype == np.uint8:
        img = raw.astype(np.float32) / 255.0
    elif raw.dtype == np.uint16:
        img = raw.astype(np.float32) / 65535.0
    elif raw.dtype in (np.float32, np.float64):
        img = np.clip(raw.astype(np.float32), 0.0, 1.0)
    else:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    elif img.ndim == 3 and img.shape[-1] in (3, 4):
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)  # OpenCV reads BGR(A)
    else:
        raise ValueError(f"{path}: expected a grey, RGB or RGBA image, got shape {raw.shape}")
    if min(img.shape[:2]) < 8:
        raise ValueError(f"{path}: image of {img.shape[1]}x{img.shape[0]} px is too small for a fisheye photo")
    return img


@dataclasses.dataclass(frozen=True)
class ImageCircle:
    """A photo's image circle: centre (cx, cy) and radius in pixels (x right, y down, pixel centres at integers),
    and the share of its circumference seen as an edge against the dark surround."""

    cx: float
    cy: float
    radius: float
    seen: float

    def as_list(self) -> list[float]:
        return [round(self.cx, 2), round(self.cy, 2), round(self.radius, 2)]


# The image circle: the photo's surround is darker than DARK (of the photo's brightest 1 %), and at least MIN_SEEN of
# the circle's rim is seen inside the frame (a full-frame fisheye, its circle cut on every side, has none).
DARK, MIN_SEEN, _FIT_ROUNDS = 0.08, 0.3, 3


def find_image_circle(rgb: np.ndarray) -> ImageCircle | None:
    """The image circle of a fisheye photo (H, W, 3) in [0, 1] whose surround is dark: a least-squares circle through
    the edge of its bright region where that edge lies inside the frame (points off the circle, such as dark
    content touching the rim, are dropped over a few refits); None when no such edge is seen (a full-frame photo,
    its circle cut by the sensor on every side) or it is not a circle."""
    h, w = rgb.shape[:2]
    grey = np.asarray(rgb, np.float32).mean(axis=-1)
    top = float(np.quantile(grey, 0.99))
    if top <= 0:
        return None
    bright = (cv2.medianBlur(grey, 3) > DARK * top).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(bright, connectivity=8)
    if count < 2:
        return None
    region = (labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    contours, _ = cv2.findContours(region, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(contours, key=len)[:, 0, :].astype(np.float64)
    inside = (pts[:, 0] > 1) & (pts[:, 0] < w - 2) & (pts[:, 1] > 1) & (pts[:, 1] < h - 2)
    pts = pts[inside]
    if len(pts) < 16:
        return None
    keep = np.ones(len(pts), bool)
    for i in range(2 * _FIT_ROUNDS):
        x, y = pts[keep, 0], pts[keep, 1]
        # x² + y² = 2 a x + 2 b y + c: linear in (a, b, c); r² = c + a² + b².
        sol, *_ = np.linalg.lstsq(np.stack([2 * x, 2 * y, np.ones_like(x)], 1), x * x + y * y, rcond=None)
        cx, cy = sol[0], sol[1]
        radius = math.sqrt(max(sol[2] + cx * cx + cy * cy, 0.0))
        res = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - radius)
        # First the worst 30 % dropped (dents where dark content meets the rim), then all but the points on the rim.
        keep = res <= np.quantile(res, 0.7) if i < _FIT_ROUNDS else res < max(1.5, 0.01 * radius)
        if keep.sum() < 16:
            return None
    seen = float(keep.sum()) / (2 * math.pi * radius)
    if seen < MIN_SEEN or radius < 8:
        return None
    return ImageCircle(float(cx), float(cy), float(radius), min(seen, 1.0))


def photo_square(rgb: np.ndarray, circle: ImageCircle | None = None) -> np.ndarray:
    """The square of the photo that the FOV circle is inscribed in: the centred square of the shorter side, or the
    square round `circle` (black where it reaches past the frame)."""
    h, w = rgb.shape[:2]
    if circle is None:
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        return rgb[top : top + side, left : left + side]
    # A square of 2·radius px centred on the circle: an affine shift with zero fill (sub-pixel centre kept).
    side = max(2, int(round(2 * circle.radius)))
    c = (side - 1) / 2
    shift = np.array([[1.0, 0.0, circle.cx - c], [0.0, 1.0, circle.cy - c]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP  # `shift` maps the square's pixels to the photo's
    return cv2.warpAffine(np.asarray(rgb, np.float32), shift, (side, side), flags=flags,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip


def prepare_photo(
    rgb: np.ndarray,
    xi: float,
    *,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    size: int = 64,
    circle: ImageCircle | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) RGB in [0, 1] of a fisheye whose `fov_deg` circle is inscribed in the centred square of the shorter
    side (or is `circle`, `find_image_circle`'s) → the model's (size, size, 3) RGB and (size, size) bool mask.

    The photo is scaled so that its lens curve matches the model's image: the model's circle (radius size/2) is the
    175° FOV, so a photo circle of FOV F lands at radius size/2 · ρ(F/2) / ρ(87.5°), ρ(θ) = sin θ / (cos θ + ξ):
    a wider photo is cropped to 175°, a narrower one sits inside a black border. Pixels outside both circles are
    black (as in training) and masked.
    """
    lens.check_lens(xi, fov_deg)
    lens.check_lens(xi, lens.DEFAULT_FOV_DEG)
    square = photo_square(rgb, circle)
    side = square.shape[0]
    theta_photo = math.radians(fov_deg) / 2
    theta_model = math.radians(lens.DEFAULT_FOV_DEG) / 2
    # The photo's circle, in model pixels.
    content_r = size / 2 * lens.unified_radius_np(theta_photo, xi) / lens.unified_radius_np(theta_model, xi)
    scaled = max(1, round(2 * content_r))
    interp = cv2.INTER_AREA if scaled < side else cv2.INTER_LINEAR
    resized = cv2.resize(square, (scaled, scaled), interpolation=interp)
    canvas = np.zeros((size, size, 3), np.float32)
    # Centre `resized` on the canvas: crop it when larger, pad when smaller.
    off = (scaled - size) // 2
    if off >= 0:
        canvas[:] = resized[off : off + size, off : off + size]
    else:
        canvas[-off : -off + scaled, -off : -off + scaled] = resized
    u = np.linspace(-1.0, 1.0, size)
    r = np.hypot(u[:, None], u[None, :])  # the data pipeline's fisheye convention: corner centres at ±1
    mask = (r <= 1.0) & (r <= content_r / (size / 2))
    canvas[~mask] = 0.0
    return canvas, mask


def _check_aspect(w: int, h: int, image_size: tuple[int, int]) -> None:
    cal_w, cal_h = image_size
    sx, sy = w / cal_w, h / cal_h
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise ValueError(f"the photo is {w}x{h} px, the calibration is for {cal_w}x{cal_h}: not the same aspect")


def calibrated_view(
    rgb: np.ndarray, camera: Camera, *, announce=print, where: str = "the calibration"
) -> tuple[np.ndarray, Camera, np.ndarray | None]:
    """A photo taken by `camera` → (photo, radial camera, valid): the photo remapped exactly to the radially
    symmetric camera of the same lens (`camera.remap_to_radial`) when the camera has non-radial terms, else as it is
    (valid None). A camera without an image size (an OpenCV file holding K and D only) takes the photo's, said in one
    line through `announce`; a photo of another size is taken as the calibrated image resized (same aspect)."""
    h, w = rgb.shape[:2]
    if camera.image_size is None:
        announce(f"{where} gives no image size: taking the photo's own, {w}x{h} px")
        camera = camera.with_image_size((w, h))
    if camera.is_radial:
        return rgb, camera, None
    _check_aspect(w, h, camera.image_size)
    if camera.image_size != (w, h):
        camera = camera.resized((w, h))
    radial, valid = remap_to_radial(rgb, camera)
    return radial, camera.radial_camera(), valid


def prepare_calibrated_photo(
    rgb: np.ndarray,
    calib: calibration.OpenCVCalibration | Camera,
    *,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    size: int = 64,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) RGB in [0, 1] of a photo with a calibration of a radially symmetric camera (an OpenCV fisheye
    calibration, or a radial `camera.Camera`: `calibrated_view` makes one of any camera) → the model's (size, size, 3)
    RGB and (size, size) bool mask, in the calibrated lens itself (no resampling to another lens).

    The photo is centred on the principal point and scaled so that the model's `fov_deg` circle (θ = FOV/2 at
    f · r(θ) px) is inscribed in the output, as the training fisheyes are (corner pixel centres at ±1). A photo
    of another size than the calibration's is taken as the calibrated image resized (its aspect must match).
    Pixels outside the model's circle or the photo's image circle (or, with `valid` (H, W) bool, on invalid photo
    pixels) are black and masked.
    """
    if isinstance(calib, Camera) and not calib.is_radial:
        raise ValueError("the camera has non-radial terms: remap the photo first (calibrated_view)")
    h, w = rgb.shape[:2]
    _check_aspect(w, h, calib.image_size)
    cal_w, cal_h = calib.image_size
    sx, sy = w / cal_w, h / cal_h
    calib.lens.check(fov_deg)  # the model reads the photo out to θ = FOV/2: the curve must not fold before it
    scale = (sx + sy) / 2
    cx, cy = ((c + 0.5) * s - 0.5 for c, s in zip(calib.centre_xy, (sx, sy), strict=True))
    rim = calib.focal_px * scale * float(calib.lens.radius_np(np.float64(math.radians(fov_deg) / 2)))  # photo px
    # Area-average down to about the output's resolution first, then map each output pixel to its photo point.
    shrink = min(1.0, (size - 1) / (2 * rim))
    small = cv2.resize(rgb, (max(1, round(w * shrink)), max(1, round(h * shrink))), interpolation=cv2.INTER_AREA)
    kx, ky = small.shape[1] / w, small.shape[0] / h
    t = np.linspace(-1.0, 1.0, size)
    v, u = np.meshgrid(t, t, indexing="ij")
    map_x = ((cx + 0.5 + rim * u) * kx - 0.5).astype(np.float32)
    map_y = ((cy + 0.5 + rim * v) * ky - 0.5).astype(np.float32)
    canvas = cv2.remap(small.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    r = np.hypot(u, v)
    mask = (r <= 1.0) & (r * rim <= calib.circle_px * scale)
    if valid is not None:
        rows = np.clip(np.floor(cy + 0.5 + rim * v), 0, h - 1).astype(int)
        cols = np.clip(np.floor(cx + 0.5 + rim * u), 0, w - 1).astype(int)
        mask &= np.asarray(valid, bool)[rows, cols]
    canvas[~mask] = 0.0
    return canvas, mask


def predict_photo(
    image_path: str | os.PathLike,
    xi: float | None = None,
    *,
    calib: str | os.PathLike | calibration.OpenCVCalibration | Camera | None = None,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    workdir: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    step: int | None = None,
    lens_model: str | os.PathLike | None = None,
    circle: str | ImageCircle | None = None,
    tilt: tuple[float, float] | None = None,
    announce=print,
) -> dict[str, Any]:
    """Predict depth for a fisheye photo with the run's model; write <out>.png (colourised) and <out>.npy (metres,
    (64, 64) float32, 0 outside the FOV). `out` defaults to <image stem>_depth in the current directory. `step`: the
    checkpoint (default: the latest; when it is damaged, the newest intact one, with a warning).

    With neither `xi` nor `calib` the lens is estimated from the photo by the lens estimator of the run `lens_model`
    (default runs/latest-lens; `train.py --task lens`), said through `announce`, written to <out>_lens.json and
    used as the unified lens of that ξ; the photo's 175° circle is taken as inscribed (`fov_deg` must be 175).

    Without `calib`, the photo's FOV circle is the one inscribed in its centred square (`circle` None or
    "inscribed"), the circle found in the photo (`circle="auto"`: `find_image_circle`, said through `announce`; the
    inscribed one where none is seen) or a given `ImageCircle`.

    The lens is the unified model's `xi` (with the photo's `fov_deg`), or `calib`: a camera calibration
    (`camera.read_calibration`: a KITTI-360 / camodocal MEI YAML, a WoodScape JSON, an OpenCV fisheye file or a lens
    spec file; or a `camera.Camera` or `calibration.OpenCVCalibration`), which gives the photo's own centre, focal
    length and lens. Non-radial terms are removed by an exact remap to the radially symmetric camera
    (`calibrated_view`); the model then samples the photo through the calibrated radial lens.

    tilt: the camera's (pitch, roll) in degrees (its gravity, from an IMU or the mount; `darswin_jax.level`): the
    model's view is levelled first, predicted level, and the depth mapped back; pixels whose ray leaves the level
    view get none (0, out of the mask)."""
    from darswin_jax import data
    from darswin_jax.train.inference import Predictor, data_mesh

    if xi is not None and calib is not None:
        raise ValueError("give the photo's lens once: either --xi (unified model) or --calib (a camera calibration)")
    _check_circle(circle)
    if tilt is not None:
        from darswin_jax.level import tilt_rotation

        tilt = tuple(float(x) for x in tilt)
        if len(tilt) != 2:
            raise ValueError(f"--tilt is the camera's pitch and roll in degrees (PITCH,ROLL), got {tilt}")
        tilt_rotation(*tilt)  # a bad angle fails before any work
    if calib is not None and circle not in (None, "inscribed"):
        raise ValueError("--circle does not apply with --calib: the calibration gives the photo's centre and scale")
    auto = xi is None and calib is None
    if auto:
        if not math.isclose(fov_deg, lens.DEFAULT_FOV_DEG):
            raise ValueError(
                f"--lens auto: the lens estimator reads photos whose {lens.DEFAULT_FOV_DEG:g}° circle is inscribed; "
                f"--fov-deg {fov_deg:g} does not apply (give the lens with --xi and --fov-deg, or --calib)"
            )
    elif lens_model is not None:
        raise ValueError("--lens-model is the lens estimator of --lens auto; the photo's lens is given here already")
    elif calib is None:
        xi = _check_xi_arg(xi, fov_deg)
    prefix = pathlib.Path(out) if out is not None else pathlib.Path(pathlib.Path(image_path).stem + "_depth")
    check_writable(prefix.parent, "--out" if out is not None else "the current folder")  # before any work
    estimator = None
    if auto:
        from darswin_jax.train.lens_estimation import load_estimator, resolve_lens_run

        resolve_lens_run(lens_model)  # both runs are found before either model loads
        require_depth_run(workdir)
        estimator = load_estimator(lens_model)
    rgb = read_photo(image_path)
    circle = _photo_circle(rgb, circle, announce) if calib is None else None
    estimate = lens_json = None
    if auto:
        from darswin_jax.train.lens_estimation import estimate_lens, write_lens_json

        size, est_fov = estimator[1].image_size, estimator[1].fov_deg
        view = prepare_photo(rgb, 0.0, fov_deg=est_fov, size=size, circle=circle)[0]  # at 175° any ξ fills it
        estimate = estimate_lens(view, estimator)
        if circle is not None:
            estimate["circle"] = circle.as_list()
        xi = float(estimate["xi"])
        lens_json = write_lens_json(estimate, prefix.with_name(prefix.name + "_lens.json"))
        announce(f"estimated lens: unified ξ = {xi:.3f} (lens estimator {estimate['estimator']}, step "
                 f"{estimate['step']}); wrote {lens_json}")  # fmt: skip
    valid = None
    if calib is not None:
        where = f"calibration {os.fspath(calib)}" if isinstance(calib, (str, os.PathLike)) else "the calibration"
        # A lens spec has no image size of its own: the photo's, its fov_deg circle inscribed.
        spec_size = (rgb.shape[1], rgb.shape[0]) if lens_spec_text(calib) is not None else None
        calib = read_calibration(calib, image_size=spec_size, fov_deg=fov_deg)
        rgb, calib, valid = calibrated_view(rgb, calib, where=where)
    require_depth_run(workdir)
    if calib is not None:  # before the model loads
        _check_calibrated_lens(calib, _model_fov(workdir), where)
    model, config, run, step = load_run(workdir, step=step, fallback=step is None)
    import jax

    if calib is None:
        inp, mask = prepare_photo(rgb, xi, fov_deg=fov_deg, size=config.image_size, circle=circle)
        curve, title = np.array([xi], np.float32), f"ξ = {xi:g}, FOV {fov_deg:g}°"
    else:
        inp, mask = prepare_calibrated_photo(rgb, calib, fov_deg=config.fov_deg, size=config.image_size, valid=valid)
        curve = jax.tree.map(lambda c: np.array([c], np.float32), calib.lens)  # a batch of one lens
        params = ", ".join(f"{getattr(calib.lens, f.name):.3g}" for f in dataclasses.fields(calib.lens))
        title = f"{calib.source} {type(calib.lens).__name__}({params}), FOV {calib.fov_deg:.0f}°"
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    if tilt is None:
        depth = predictor.predict(data.normalize_rgb(inp)[None], curve)[0]
    else:
        from darswin_jax import level

        one = xi if calib is None else calib.lens
        view = level.level_image(inp, one, *tilt, fov_deg=config.fov_deg)[0]
        depth, covered = level.level_depth_back(
            predictor.predict(data.normalize_rgb(view)[None], curve)[0], one, *tilt, fov_deg=config.fov_deg
        )
        mask = mask & covered
        title += f", levelled by pitch {tilt[0]:g}°, roll {tilt[1]:g}°"
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    if auto:
        title = f"estimated {title}"
    png, npy = save_depth(depth, inp, mask, prefix, title=f"{run.model} step {step}, {title}")
    out = {"depth": depth, "mask": mask, "png": png, "npy": npy, "step": step, "circle": circle}
    if auto:
        out.update(lens=estimate, lens_json=lens_json)
    return out


def _check_circle(circle: str | ImageCircle | None) -> None:
    """ValueError unless `circle` is None, "inscribed", "auto" or an ImageCircle (before any work is done)."""
    if circle not in (None, "inscribed", "auto") and not isinstance(circle, ImageCircle):
        raise ValueError(f"--circle must be inscribed or auto, got {circle!r}")


def _photo_circle(rgb: np.ndarray, circle: str | ImageCircle | None, announce) -> ImageCircle | None:
    """The ImageCircle a photo is read through (None: the one inscribed in its centred square)."""
    if circle != "auto":
        return circle if isinstance(circle, ImageCircle) else None
    found = find_image_circle(rgb)
    if found is None:
        announce("image circle: none seen against a dark surround; the circle inscribed in the centred square is used")
    else:
        announce(f"image circle: centre ({found.cx:.1f}, {found.cy:.1f}) px, radius {found.radius:.1f} px "
                 f"({found.seen:.0%} of its rim seen)")  # fmt: skip
    return found


def _check_xi_arg(xi: float, fov_deg: float) -> float:
    """--xi as a float: a unified lens ξ >= 0 valid over the photo's FOV and the model's 175° (real fisheyes are often
    ξ 1.5-2.5: any ξ is taken; the models here are trained on ξ in [0, 1] and zero-shot beyond)."""
    xi = float(xi)
    if not math.isfinite(xi) or xi < 0.0:
        raise ValueError(f"--xi must be a finite unified-model ξ >= 0, got {xi}")
    lens.check_lens(xi, fov_deg)
    lens.check_lens(xi, lens.DEFAULT_FOV_DEG)
    return xi


def read_export_metadata(artefact: str | os.PathLike) -> dict[str, Any]:
    """The JSON that `python -m darswin_jax.export` writes beside an artefact (<artefact>.json)."""
    import json

    meta = pathlib.Path(os.fspath(artefact) + ".json")
    if not pathlib.Path(artefact).is_file():
        raise FileNotFoundError(f"exported model {artefact} does not exist")
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} does not exist: it is written by python -m darswin_jax.export with the model")
    return json.loads(meta.read_text())


def predict_onnx(
    image_path: str | os.PathLike,
    onnx_path: str | os.PathLike,
    xi: float | None = None,
    *,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    out: str | os.PathLike | None = None,
    circle: str | ImageCircle | None = None,
    announce=print,
) -> dict[str, Any]:
    """`predict_photo` through an exported ONNX model run by onnxruntime: the same preprocessing (size, FOV and
    normalisation from its JSON), the same outputs. A baked-lens model takes the photo to be of its lens (`xi`, if
    given, must be that lens' ξ); a lens-input model of the unified family takes `xi`. The network runs in
    onnxruntime; JAX computes only a lens-input model's unprojection table (once per photo)."""
    _check_circle(circle)
    meta = read_export_metadata(onnx_path)
    if meta.get("format") != "onnx":
        raise ValueError(f"{onnx_path} is a {meta.get('format')} export; --onnx runs an ONNX one")
    info, size = meta["lens"], int(meta["image"]["size"])
    if info["mode"] == "baked":
        family, _, params = info["spec"].partition(":")
        if family != "unified":
            raise ValueError(f"{onnx_path} bakes in the lens {info['spec']}; --onnx prepares photos of unified-model "
                             "lenses only (bake one in with --lens unified:XI)")  # fmt: skip
        baked = float(params)
        if xi is not None and not math.isclose(float(xi), baked, abs_tol=1e-6):
            raise ValueError(f"--xi {xi:g}: {onnx_path} is exported for the lens ξ = {baked:g} only")
        xi = baked
    elif info["family"] != "unified":
        raise ValueError(f"{onnx_path} takes a {info['family']} lens; --onnx runs unified-family lens inputs only")
    elif xi is None:
        raise ValueError(f"{onnx_path} takes the lens as an input: give the photo's --xi")
    xi = _check_xi_arg(xi, fov_deg)
    try:
        import onnxruntime
    except ImportError:
        raise ImportError('--onnx needs onnxruntime: python -m pip install -e ".[export]"') from None
    prefix = pathlib.Path(out) if out is not None else pathlib.Path(pathlib.Path(image_path).stem + "_depth")
    check_writable(prefix.parent, "--out" if out is not None else "the current folder")
    rgb = read_photo(image_path)
    circle = _photo_circle(rgb, circle, announce)
    inp, mask = prepare_photo(rgb, xi, fov_deg=fov_deg, size=size, circle=circle)
    norm = meta["image"]["normalisation"]
    image = ((inp - np.asarray(norm["mean"], np.float32)) / np.asarray(norm["std"], np.float32))[None]
    feeds = {"image": image.astype(np.float32)}
    if info["mode"] == "input":
        feeds["xi"] = np.array([xi], np.float32)
        if info.get("table"):
            feeds["table"] = lens_table(meta, lens.UnifiedLens(np.array([xi], np.float32)))
    session = onnxruntime.InferenceSession(os.fspath(onnx_path), providers=["CPUExecutionProvider"])
    depth = session.run(["depth"], feeds)[0][0]
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    title = f"{meta['model']} step {meta['step']} (ONNX), ξ = {xi:g}, FOV {fov_deg:g}°"
    png, npy = save_depth(depth, inp, mask, prefix, title=title)
    return {"depth": depth, "mask": mask, "png": png, "npy": npy, "step": meta["step"]}


def lens_table(meta: dict[str, Any], curve) -> np.ndarray:
    """The unprojection table input of a lens-input export (its metadata `meta`) for a lens batch `curve` (fields
    of shape (B,)): (B, S², k) int32, as the JAX model computes it."""
    import jax

    from darswin_jax.models.io import knn_tables

    config = model_config(meta["model"], meta["config"], meta.get("overrides", {}))
    return np.asarray(jax.jit(lambda c: knn_tables(meta["model"], config, c))(curve), np.int32)


def _model_fov(workdir: str | os.PathLike | None) -> float:
    """The field of view (degrees) the run's model reads its input over, from its run.json (no model is built)."""
    run = load_run_config(resolve_workdir(workdir))
    return float(getattr(model_config(run.model, run.config, run.overrides), "fov_deg", lens.DEFAULT_FOV_DEG))


def _check_calibrated_lens(camera: Camera, fov_deg: float, where: str) -> None:
    """ValueError, in one line naming the fold, unless the calibrated lens is monotone over the model's `fov_deg`:
    the model samples the photo through it out to FOV/2, wherever the photo's own image circle ends."""
    try:
        camera.lens.check(fov_deg)
    except ValueError:
        fold = 2 * math.degrees(camera.lens.max_angle())
        raise ValueError(
            f"{where}: its lens {camera.lens!r} folds at a {fold:.4g}° field of view (r(θ) stops growing at θ = "
            f"{fold / 2:.4g}°), inside the {fov_deg:g}° the model reads: it was fitted over too narrow a field of "
            "view for this model; calibrate the camera with the pattern out to the rim of its image"
        ) from None


def save_depth(
    depth: np.ndarray, rgb: np.ndarray, mask: np.ndarray, prefix: pathlib.Path, *, title: str = ""
) -> tuple[pathlib.Path, pathlib.Path]:
    """<prefix>.npy (depth, metres) and <prefix>.png (the model's input beside the colourised depth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prefix.parent.mkdir(parents=True, exist_ok=True)
    npy = prefix.with_suffix(".npy")
    png = prefix.with_suffix(".png")
    np.save(npy, depth)
    fig, axes = plt.subplots(1, 2, figsize=(7.5, 3.6), dpi=120)
    axes[0].imshow(np.clip(rgb, 0, 1))
    axes[0].set_title("input (model view)")
    shown = np.ma.masked_where(~mask, depth)
    im = axes[1].imshow(shown, cmap="magma_r", vmin=0.0, vmax=max(float(depth[mask].max(initial=0.0)), 1e-3))
    axes[1].set_title("depth (m)")
    fig.colorbar(im, ax=axes[1], fraction=0.046, pad=0.04)
    for ax in axes:
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(png)
    plt.close(fig)
    return png, npy
