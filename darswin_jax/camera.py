"""Real fisheye cameras (docs/lenses.md#real-cameras-kitti-360-woodscape-opencv): a calibration file read into one
`Camera`, its exact projection and unprojection, and the exact remap of its image to the radially symmetric camera
that DarSwin samples.

A `Camera` is a radial lens r(θ) (a `lens.RadialLens`, in units of the focal length), the focal length f in px, the
principal point, the image size and the calibration's non-radial terms: per-axis pixel scales (MEI's γ1 ≠ γ2,
WoodScape's aspect ratio, OpenCV's fx ≠ fy), OpenCV's skew and MEI's tangential terms p1, p2. `read_calibration`
reads, telling them apart by their content:

- KITTI-360's fisheye cameras (`calibration/image_02.yaml`, `image_03.yaml`): camodocal's MEI model, written by
  cv::FileStorage with its `%YAML:1.0` header (read with `cv2.FileStorage`; plain YAML parsers reject the header);
- WoodScape / SynWoodScape's per-image JSON (`intrinsic.model: radial_poly`);
- OpenCV fisheye calibrations (`cv2.fisheye`: K and D, as `cv2.FileStorage` writes them in YAML, JSON or XML);
- this package's lens specs (`kb:...`, `unified:0.6`, ... as text or a one-line text file), with an image size.

Conventions: camera frame as OpenCV's (x right, y down, z forward); pixels (u, v) = (column, row) of the original
image, pixel centres at integers ((0, 0) is the centre of the top-left pixel). `project` and `unproject` take numpy
arrays (float64 on the host) or jax arrays (jnp, traceable under `jit` with the camera a constant); a point or pixel
without a valid ray (beyond the lens' fold or domain, no direction, not finite) gives a row of NaN.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import calibration, lens_text
from darswin_jax.lens import (
    DEFAULT_FOV_DEG,
    KannalaBrandt,
    RadialLens,
    ThetaPolynomial,
    UnifiedPolynomial,
    host_lens,
)

__all__ = ["Camera", "lens_spec_text", "radial_map", "read_calibration", "remap_to_radial"]

# The Newton steps that undo MEI's tangential terms on its normalised plane, from the radial solution: on
# KITTI-360's calibrations 2 already converge in float64; the rest is margin for stronger terms.
_TANGENTIAL_STEPS = 8
# A FOV that the lens would fold inside the image circle is cut this fraction below the fold (as calibration.py).
_FOLD_MARGIN = 1e-2
# WoodScape's radial_poly has exactly k1..k4.
_WOODSCAPE_ORDER = 4
# The keys an OpenCV FileStorage calibration holds its camera matrix under (calibration.py reads them).
_OPENCV_K_KEYS = ("K", "camera_matrix", "cameraMatrix", "intrinsics")


def _float_rows(xp, values, width: int, what: str):
    """`values` as a float array of shape (..., width) (float64 in numpy); ValueError naming `what` otherwise."""
    out = xp.asarray(values, dtype=np.float64 if xp is np else None)
    if out.ndim < 1 or out.shape[-1] != width:
        raise ValueError(f"{what} of shape (..., {width}), got {tuple(out.shape)}")
    if not xp.issubdtype(out.dtype, xp.floating):
        out = out.astype(xp.float32 if xp is jnp else np.float64)
    return out


def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def _number(value, what: str) -> float:
    """A finite float (not a bool or text), else ValueError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what} is not finite ({value})")
    return value


def _size(size, what: str) -> tuple[int, int]:
    """(width, height) as two positive integers, else ValueError naming `what`."""
    values = np.asarray(size, dtype=np.float64).reshape(-1)
    if values.shape != (2,) or not np.all(np.isfinite(values)) or np.any(values < 1) or np.any(values % 1):
        raise ValueError(f"{what} must be (width, height) in whole px >= 1, got {size!r}")
    return int(values[0]), int(values[1])


@dataclasses.dataclass(frozen=True)
class Camera:
    """A calibrated camera: a ray at incidence angle θ and azimuth φ (in the image plane, from +x towards +y) lands at

        (a, b) = r(θ) (cos φ, sin φ) + T(m(θ) (cos φ, sin φ))     (T: MEI's tangential terms, else 0)
        u = cx + f (sx a + skew b),   v = cy + f sy b

    with r the radial lens (focal units), f = `focal_px`, (cx, cy) = `centre_xy`, (sx, sy) = `scale_xy`, and for
    MEI m(θ) = sin θ / (cos θ + ξ) and T(x, y) = (2 p1 x y + p2 (ρ² + 2 x²), p1 (ρ² + 2 y²) + 2 p2 x y), ρ² = x² + y²
    (camodocal's Brown terms on its normalised plane). The camera is radially symmetric (`is_radial`) when the
    non-radial terms vanish: sx = sy = 1, skew = 0, p1 = p2 = 0.
    """

    lens: RadialLens
    focal_px: float
    centre_xy: tuple[float, float]
    image_size: tuple[int, int] | None = None  # (width, height) px; None for an OpenCV file holding K and D only
    scale_xy: tuple[float, float] = (1.0, 1.0)
    skew: float = 0.0
    tangential: tuple[float, float] = (0.0, 0.0)  # MEI's (p1, p2)
    source: str = "lens spec"  # the format it was read from
    name: str = ""

    def __post_init__(self):
        set_ = object.__setattr__
        if not isinstance(self.lens, RadialLens):
            raise ValueError(f"a camera's lens must be a RadialLens, got {self.lens!r}")
        set_(self, "lens", host_lens(self.lens))
        focal = _number(self.focal_px, "the focal length")
        if focal <= 0:
            raise ValueError(f"the focal length must be > 0 px, got {focal}")
        set_(self, "focal_px", focal)
        pair = {}
        for field in ("centre_xy", "scale_xy", "tangential"):
            value = tuple(getattr(self, field))
            if len(value) != 2:
                raise ValueError(f"the camera's {field} must be a pair, got {value!r}")
            pair[field] = tuple(_number(v, f"the camera's {field}") for v in value)
            set_(self, field, pair[field])
        if min(pair["scale_xy"]) <= 0:
            raise ValueError(f"the camera's pixel scales must be > 0, got {pair['scale_xy']}")
        set_(self, "skew", _number(self.skew, "the camera's skew"))
        if self.image_size is not None:
            set_(self, "image_size", _size(self.image_size, "the camera's image size"))
        if any(pair["tangential"]) and not isinstance(self.lens, UnifiedPolynomial):
            raise ValueError(
                "tangential terms (p1, p2) act on MEI's normalised plane: they need a UnifiedPolynomial lens"
            )

    # ---------------------------------------------------------------------------------------------------------------
    @property
    def is_radial(self) -> bool:
        """True when the camera is radially symmetric about its principal point (no non-radial term)."""
        return self.scale_xy == (1.0, 1.0) and self.skew == 0.0 and self.tangential == (0.0, 0.0)

    @property
    def max_angle(self) -> float:
        """The largest incidence angle (rad) with a unique pixel: the lens' fold or the end of its domain."""
        return self.lens.max_angle()

    @property
    def circle_px(self) -> float:
        """The radius (px) of the largest circle about the principal point that stays inside the image."""
        width, height = self._need_size("circle_px")
        cx, cy = self.centre_xy
        return min(cx + 0.5, cy + 0.5, width - 0.5 - cx, height - 0.5 - cy)

    @property
    def fov_deg(self) -> float:
        """2 θ at `circle_px` (radially; cut 1 % below the fold when the lens folds inside the circle)."""
        limit = self.max_angle * (1 - _FOLD_MARGIN)
        rim = self.circle_px / self.focal_px
        theta = float(self.lens.angle_np(np.float64(rim))) if rim < self.lens.radius_np(np.float64(limit)) else limit
        return 2 * math.degrees(theta)

    def _need_size(self, what: str) -> tuple[int, int]:
        if self.image_size is None:
            raise ValueError(f"{what} needs the camera's image size, which its calibration does not give")
        return self.image_size

    def with_image_size(self, size) -> Camera:
        """The same camera with its image size set (for a calibration that has none)."""
        return dataclasses.replace(self, image_size=_size(size, "the image size"))

    def resized(self, size) -> Camera:
        """The camera of the same image resized to `size` (width, height): every pixel scales about the image's
        corner (u' + 0.5 = (u + 0.5) · W' / W), a different scale per axis becoming a non-radial term."""
        width, height = self._need_size("resized")
        new_w, new_h = _size(size, "the new image size")
        kx, ky = new_w / width, new_h / height
        k = (kx + ky) / 2
        cx, cy = self.centre_xy
        sx, sy = self.scale_xy
        return dataclasses.replace(
            self,
            focal_px=self.focal_px * k,
            centre_xy=((cx + 0.5) * kx - 0.5, (cy + 0.5) * ky - 0.5),
            image_size=(new_w, new_h),
            scale_xy=(sx * kx / k, sy * ky / k),
            skew=self.skew * kx / k,
        )

    def radial_camera(self, size=None) -> Camera:
        """The radially symmetric camera with this camera's lens and focal length, its principal point at the centre
        of an image of `size` (width, height; default this camera's), and no non-radial term: the camera DarSwin
        samples. `remap_to_radial` maps this camera's image to it."""
        width, height = (
            _size(size, "the radial camera's size") if size is not None else self._need_size("radial_camera")
        )
        return Camera(
            self.lens,
            self.focal_px,
            ((width - 1) / 2, (height - 1) / 2),
            (width, height),
            source=self.source,
            name=self.name,
        )

    # ---------------------------------------------------------------------------------------------------------------
    def _radius(self, theta, xp):
        return self.lens.radius_np(theta) if xp is np else self.lens.radius(theta)

    def _angle(self, radius, xp):
        return self.lens.angle_np(radius) if xp is np else self.lens.angle(radius)

    def _plane_to_image(self, a, b):
        cx, cy = self.centre_xy
        sx, sy = self.scale_xy
        return cx + self.focal_px * (sx * a + self.skew * b), cy + self.focal_px * sy * b

    def _image_to_plane(self, u, v):
        cx, cy = self.centre_xy
        sx, sy = self.scale_xy
        b = (v - cy) / (self.focal_px * sy)
        return ((u - cx) / self.focal_px - self.skew * b) / sx, b

    def _distort(self, x, y):
        """MEI's plane point p → p (1 + k1 ρ² + k2 ρ⁴) + T(p) and its 2 x 2 Jacobian (camodocal's distortion)."""
        k1, k2 = self.lens.k1, self.lens.k2
        p1, p2 = self.tangential
        xx, yy, xy = x * x, y * y, x * y
        rho2 = xx + yy
        radial = 1 + rho2 * (k1 + k2 * rho2)
        xd = x * radial + 2 * p1 * xy + p2 * (rho2 + 2 * xx)
        yd = y * radial + p1 * (rho2 + 2 * yy) + 2 * p2 * xy
        d_radial = 2 * k1 + 4 * k2 * rho2  # ∂radial/∂x = x · d_radial
        j_xx = radial + xx * d_radial + 2 * p1 * y + 6 * p2 * x
        j_xy = xy * d_radial + 2 * p1 * x + 2 * p2 * y
        j_yy = radial + yy * d_radial + 6 * p1 * y + 2 * p2 * x
        return xd, yd, j_xx, j_xy, j_yy  # the Jacobian is symmetric: ∂yd/∂x = ∂xd/∂y

    def project(self, points):
        """(..., 3) camera-frame points (x right, y down, z forward) → (..., 2) pixels (u, v) of the original image.

        Rows are NaN where the point has no valid pixel: at the origin, not finite, or at an incidence angle at or
        beyond `max_angle` (the lens' fold, where two angles would share a pixel, or the end of its domain). Pixels
        outside the image are returned as they are (`in_image` tells them)."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):  # inf and NaN rows become NaN rows
            return self._project(points)

    def _project(self, points):
        xp = _xp(points)
        p = _float_rows(xp, points, 3, "project takes points")
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        chi = xp.hypot(x, y)
        theta = xp.arctan2(chi, z)
        valid = xp.isfinite(theta) & ((chi > 0) | (z > 0)) & (theta < self.max_angle)
        theta = xp.where(valid, theta, 0.0)
        has_dir = chi > 0
        safe_chi = xp.where(has_dir, chi, 1.0)
        cos_phi = xp.where(has_dir, x / safe_chi, 1.0)
        sin_phi = xp.where(has_dir, y / safe_chi, 0.0)
        if self.tangential == (0.0, 0.0):
            r = self._radius(theta, xp)
            a, b = r * cos_phi, r * sin_phi
        else:
            m = xp.sin(theta) / (xp.cos(theta) + self.lens.xi)
            a, b, *_ = self._distort(m * cos_phi, m * sin_phi)
        u, v = self._plane_to_image(a, b)
        uv = xp.stack([u, v], axis=-1)
        return xp.where(valid[..., None], uv, xp.nan)

    def unproject(self, uv):
        """(..., 2) pixels (u, v) → (..., 3) unit rays in the camera frame (x right, y down, z forward).

        Rows are NaN where the pixel has no ray: not finite, or beyond the largest radius the lens reaches (its fold
        or the end of its domain). The inverse of `project` over the lens' valid angles."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return self._unproject(uv)

    def _unproject(self, uv):
        xp = _xp(uv)
        q = _float_rows(xp, uv, 2, "unproject takes pixels")
        a, b = self._image_to_plane(q[..., 0], q[..., 1])
        finite = xp.isfinite(a) & xp.isfinite(b)
        a, b = xp.where(finite, a, 0.0), xp.where(finite, b, 0.0)
        r_max = self.lens.max_radius()
        if self.tangential == (0.0, 0.0):
            r = xp.hypot(a, b)
            ex, ey = a, b
            valid = finite & (r < r_max)
        else:
            ex, ey, converged = self._undistort(a, b, xp)
            m = xp.hypot(ex, ey)
            r = m * (1 + m * m * (self.lens.k1 + self.lens.k2 * m * m))
            valid = finite & converged & (m < self.lens.max_plane_radius()) & (r < r_max)
        theta = self._angle(xp.where(valid, r, 0.0), xp)
        e = xp.hypot(ex, ey)
        has_dir = e > 0
        safe_e = xp.where(has_dir, e, 1.0)
        cos_phi = xp.where(has_dir, ex / safe_e, 1.0)
        sin_phi = xp.where(has_dir, ey / safe_e, 0.0)
        s = xp.sin(theta)
        rays = xp.stack([s * cos_phi, s * sin_phi, xp.cos(theta)], axis=-1)
        return xp.where(valid[..., None], rays, xp.nan)

    def _undistort(self, a, b, xp):
        """MEI's plane point p with p (1 + k1 ρ² + k2 ρ⁴) + T(p) = (a, b): Newton from the radial solution.
        Returns (x, y, converged)."""
        r = xp.hypot(a, b)
        r_safe = xp.minimum(r, self.lens.max_radius() * (1 - 1e-9))
        theta = self._angle(r_safe, xp)
        m = xp.sin(theta) / (xp.cos(theta) + self.lens.xi)
        scale = xp.where(r > 0, m / xp.where(r > 0, r, 1.0), 1.0)
        x, y = a * scale, b * scale
        for _ in range(_TANGENTIAL_STEPS):
            xd, yd, j_xx, j_xy, j_yy = self._distort(x, y)
            fx, fy = xd - a, yd - b
            det = j_xx * j_yy - j_xy * j_xy
            det = xp.where(det != 0, det, 1.0)
            x = x - (j_yy * fx - j_xy * fy) / det
            y = y - (j_xx * fy - j_xy * fx) / det
        xd, yd, *_ = self._distort(x, y)
        tol = 1e-9 if xp is np else 1e-4  # relative residual on the plane: float64 / float32
        converged = xp.hypot(xd - a, yd - b) <= tol * (1 + r)
        return x, y, converged

    def in_image(self, uv):
        """(..., 2) pixels → (...,) bool: inside the image ([-0.5, W - 0.5) x [-0.5, H - 0.5)), finite."""
        width, height = self._need_size("in_image")
        uv = np.asarray(uv, np.float64)
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)


# ---------------------------------------------------------------------------------------------------------------------
def read_calibration(source, *, image_size=None, fov_deg: float = DEFAULT_FOV_DEG) -> Camera:
    """A `Camera` from a calibration file or a lens spec (module docstring): KITTI-360 / camodocal MEI YAML,
    WoodScape JSON, an OpenCV fisheye FileStorage file (YAML / JSON / XML), a text file holding one lens spec, or the
    lens spec itself (`kb:...`, `unified:0.6`, ...). A `Camera` is returned as it is, a
    `calibration.OpenCVCalibration` as its camera.

    image_size (width, height) px gives the size where the source has none (a lens spec, an OpenCV file holding K and
    D only); where the file has one it must agree. A lens spec's camera is centred, its `fov_deg` circle through the
    centres of the edge pixels of the shorter side (as the package's synthetic fisheyes).

    FileNotFoundError for a missing file; ValueError naming the file and the field for an unknown format, a missing
    or non-numeric field, a non-finite value, a corrupt file or a size that disagrees.
    """
    if isinstance(source, Camera):
        return source
    if isinstance(source, calibration.OpenCVCalibration):
        return Camera(source.lens, source.focal_px, source.centre_xy, source.image_size, source="OpenCV fisheye")
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"a calibration is a file path or a lens spec, got {source!r}")
    path = os.fspath(source)
    if not os.path.exists(path):
        if _is_spec(path, None):
            return _spec_camera(path, image_size, fov_deg, None)
        raise FileNotFoundError(
            f"calibration file {path} does not exist (nor is it a lens spec: {lens_text.LENS_SPEC_HELP})"
        )
    if not os.path.isfile(path):
        raise ValueError(f"{path} is not a file")
    try:
        camera = _read_file(path, image_size, fov_deg)
    except ValueError as err:
        if path in str(err):
            raise
        raise ValueError(f"{path}: {err}") from None
    return camera


def _read_file(path: str, image_size, fov_deg: float) -> Camera:
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text calibration file (corrupt, or not UTF-8)") from None
    if not text.strip():
        raise ValueError(f"{path}: the calibration file is empty")
    if text.lstrip().startswith("{") or path.lower().endswith(".json"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: corrupt JSON ({err})") from None
        if isinstance(data, dict) and "intrinsic" in data:
            return _woodscape_camera(path, data, image_size)
        if isinstance(data, dict) and any(k in data for k in _OPENCV_K_KEYS):
            return _opencv_camera(path, image_size)
        keys = ", ".join(map(str, data)) if isinstance(data, dict) else type(data).__name__
        raise ValueError(
            f"{path}: unknown calibration format (JSON holding {keys}; expected WoodScape's 'intrinsic' or an OpenCV "
            f"camera matrix under {', '.join(_OPENCV_K_KEYS)})"
        )
    spec = _spec_line(text, path)
    if spec is not None:
        return _spec_camera(spec, image_size, fov_deg, path)
    return _filestorage_camera(path, image_size)


def _spec_line(text: str, path: str) -> str | None:
    """The lens spec a text file holds (its one line, comments aside), or None."""
    lines = [line.split("#")[0].strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    return lines[0] if len(lines) == 1 and _is_spec(lines[0], path) else None


def lens_spec_text(source) -> str | None:
    """The lens spec `source` is or holds (a spec string, or a text file of one spec line), else None: such a
    calibration needs the image size from elsewhere (`read_calibration(image_size=...)`)."""
    if not isinstance(source, (str, os.PathLike)):
        return None
    path = os.fspath(source)
    if not os.path.exists(path):
        return path.strip() if _is_spec(path, None) else None
    if not os.path.isfile(path):
        return None
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return None if text.lstrip().startswith("{") else _spec_line(text, path)


def _in(where: str | None, message) -> str:
    """`message` prefixed by the file it concerns (a bare lens spec's messages name the spec already)."""
    return f"{where}: {message}" if where else str(message)


def _is_spec(text: str, where: str | None) -> bool:
    """True when `text` names a known lens family (its parameters then must be right: ValueError naming `where`)."""
    try:
        lens_text.split_lens_spec(text)
    except ValueError as err:
        if str(err).startswith("unknown lens"):
            return False
        raise ValueError(_in(where, err)) from None
    return True


def _spec_camera(spec: str, image_size, fov_deg: float, where: str | None) -> Camera:
    if image_size is None:
        raise ValueError(_in(where, f"the lens spec {spec.strip()!r} needs the image size (width, height)"))
    try:
        curve = lens_text.lens_from_spec(spec)
        curve.check(fov_deg)
    except ValueError as err:
        raise ValueError(_in(where, err)) from None
    width, height = _size(image_size, _in(where, "the image size"))
    focal = curve.focal_for_fov_np(fov_deg, min(width, height) - 1)
    return Camera(curve, focal, ((width - 1) / 2, (height - 1) / 2), (width, height), name=spec.strip())


def _agree(path: str, stored: tuple[int, int], image_size) -> tuple[int, int]:
    """The file's image size, checked against the one given."""
    if image_size is not None and _size(image_size, "image_size") != stored:
        given = _size(image_size, "image_size")
        raise ValueError(
            f"{path}: the calibration is for {stored[0]}x{stored[1]} px, image_size says {given[0]}x{given[1]} "
            "(for a resized image use Camera.resized)"
        )
    return stored


def _filestorage_camera(path: str, image_size) -> Camera:

    fs = calibration.open_filestorage(path)  # a parse error names the file and the line
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: corrupt or unknown calibration file (cv2.FileStorage cannot open it)")
        keys = list(fs.root().keys())
        model = fs.getNode("model_type")
        model_type = model.string() if model.isString() else None
        if model_type is not None or "mirror_parameters" in keys:
            if model_type not in (None, "MEI"):
                raise ValueError(
                    f"{path}: camodocal model_type {model_type!r} is not supported (MEI, as KITTI-360's fisheyes, is; "
                    "for KANNALA_BRANDT save an OpenCV fisheye K and D)"
                )
            return _mei_camera(path, fs, image_size)
    finally:
        fs.release()
    if any(k in keys for k in _OPENCV_K_KEYS):
        return _opencv_camera(path, image_size)
    raise ValueError(
        f"{path}: unknown calibration format (keys {', '.join(keys) or 'none'}; expected camodocal's MEI "
        f"model_type / mirror_parameters, an OpenCV camera matrix under {', '.join(_OPENCV_K_KEYS)}, WoodScape JSON "
        f"or a lens spec)"
    )


def _mei_camera(path: str, fs, image_size) -> Camera:
    """camodocal's CataCamera::Parameters::readFromYamlFile fields."""

    def field(*names: str) -> float:
        node = fs.getNode(names[0])
        for name in names[1:]:
            node = node.getNode(name) if node.isMap() else node
        label = ".".join(names)
        if node.empty() or node.isNone() or (len(names) > 1 and not fs.getNode(names[0]).isMap()):
            raise ValueError(f"{path}: missing field {label}")
        if not (node.isReal() or node.isInt()):
            raise ValueError(f"{path}: field {label} is not a number")
        value = node.real()
        if not math.isfinite(value):
            raise ValueError(f"{path}: field {label} is not finite ({value})")
        return value

    size = _size((field("image_width"), field("image_height")), f"{path}: image_width, image_height")
    xi = field("mirror_parameters", "xi")
    k1, k2, p1, p2 = (field("distortion_parameters", k) for k in ("k1", "k2", "p1", "p2"))
    gamma1, gamma2, u0, v0 = (field("projection_parameters", k) for k in ("gamma1", "gamma2", "u0", "v0"))
    if xi < 0:
        raise ValueError(f"{path}: field mirror_parameters.xi must be >= 0, got {xi}")
    if not (gamma1 > 0 and gamma2 > 0):
        raise ValueError(f"{path}: fields projection_parameters.gamma1, gamma2 must be > 0, got {gamma1}, {gamma2}")
    name = fs.getNode("camera_name")
    focal = (gamma1 + gamma2) / 2
    return Camera(
        UnifiedPolynomial(xi, k1, k2),
        focal,
        (u0, v0),
        _agree(path, size, image_size),
        scale_xy=(gamma1 / focal, gamma2 / focal),
        tangential=(p1, p2),
        source="MEI",
        name=name.string() if name.isString() else "",
    )


def _woodscape_camera(path: str, data: dict, image_size) -> Camera:
    """WoodScape's scripts/calibration (projection.py, calibration_readme.txt): ρ(θ) = k1 θ + ... + k4 θ⁴ px, the
    principal point at size / 2 + offset − 0.5, the aspect ratio multiplying v."""
    intrinsic = data["intrinsic"]
    if not isinstance(intrinsic, dict):
        raise ValueError(f"{path}: field intrinsic must be an object, got {intrinsic!r}")

    def field(name: str) -> float:
        if name not in intrinsic:
            raise ValueError(f"{path}: missing field intrinsic.{name}")
        return _number(intrinsic[name], f"{path}: field intrinsic.{name}")

    model = intrinsic.get("model")
    if model is None:
        raise ValueError(f"{path}: missing field intrinsic.model")
    if model != "radial_poly":
        raise ValueError(f"{path}: field intrinsic.model {model!r} is not supported (WoodScape's radial_poly is)")
    if "poly_order" in intrinsic and field("poly_order") != _WOODSCAPE_ORDER:
        raise ValueError(f"{path}: field intrinsic.poly_order must be 4 (k1..k4), got {intrinsic['poly_order']!r}")
    k = [field(f"k{i}") for i in range(1, _WOODSCAPE_ORDER + 1)]
    if k[0] <= 0:
        raise ValueError(f"{path}: field intrinsic.k1 (the focal length, px / rad) must be > 0, got {k[0]}")
    cx_offset, cy_offset, aspect = field("cx_offset"), field("cy_offset"), field("aspect_ratio")
    if aspect <= 0:
        raise ValueError(f"{path}: field intrinsic.aspect_ratio must be > 0, got {aspect}")
    width, height = _size((field("width"), field("height")), f"{path}: fields intrinsic.width, height")
    curve, focal = ThetaPolynomial.from_woodscape(*k)
    return Camera(
        curve,
        focal,
        (width / 2 + cx_offset - 0.5, height / 2 + cy_offset - 0.5),
        _agree(path, (width, height), image_size),
        scale_xy=(1.0, aspect),
        source="WoodScape",
        name=str(data.get("name", "")),
    )


def _opencv_camera(path: str, image_size) -> Camera:
    """cv2.fisheye: u = fx (x' + α y') + cx, v = fy y' + cy with (x', y') = θ_d (cos φ, sin φ), K[0, 1] = fx α."""
    stored = calibration.read_opencv_calibration(path)
    k_mat, size = stored["K"], stored["image_size"]
    if not np.all(np.isfinite(k_mat)):
        raise ValueError(f"{path}: the camera matrix K is not finite: {k_mat.tolist()}")
    fx, fy, skew, cx, cy = k_mat[0, 0], k_mat[1, 1], k_mat[0, 1], k_mat[0, 2], k_mat[1, 2]
    if not (fx > 0 and fy > 0) or k_mat[1, 0] != 0 or not np.array_equal(k_mat[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{path}: K is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: {k_mat.tolist()}")
    try:
        curve = KannalaBrandt.from_coeffs(stored["D"])
    except ValueError as err:
        raise ValueError(f"{path}: distortion coefficients D: {err}") from None
    if size is not None:
        size = _agree(path, _size(size, f"{path}: the image size"), image_size)
    elif image_size is not None:
        size = _size(image_size, "image_size")
    focal = (fx + fy) / 2
    return Camera(
        curve,
        focal,
        (cx, cy),
        size,
        scale_xy=(fx / focal, fy / focal),
        skew=skew / focal,
        source="OpenCV fisheye",
    )


# ---------------------------------------------------------------------------------------------------------------------
def radial_map(camera: Camera, size=None) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of `camera.radial_camera(size)`, the (u, v) px of the same ray in `camera`'s image: two
    (H, W) float64 arrays, NaN where the output pixel has no ray or the ray no pixel."""
    target = camera.radial_camera(size)
    width, height = target.image_size
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    uv = camera.project(target.unproject(np.stack([u, v], axis=-1)))
    return uv[..., 0], uv[..., 1]


def remap_to_radial(image, camera: Camera, size=None, *, nearest: bool = False, mask=None):
    """Resample `image` (H, W) or (H, W, C), taken by `camera`, to `camera.radial_camera(size)`: the same rays in a
    radially symmetric camera, the non-radial terms removed exactly (`radial_map`). → (image, valid), valid (H', W')
    bool where the output pixel's ray lands inside the input (and, with `mask` (H, W) bool, on valid input pixels).

    Bilinear by default (float output; a 1/32-px quantised cv2.remap would not be exact, so the taps are weighted in
    float64 here); `nearest=True` copies the nearest input pixel, for depth maps: every output value is one
    measurement, none is invented between two. Invalid output pixels are 0."""
    img = np.asarray(image)
    width, height = camera._need_size("remap_to_radial")
    if img.ndim not in (2, 3) or img.shape[:2] != (height, width):
        raise ValueError(
            f"the image has shape {img.shape}, the camera ({camera.source} {camera.name}".rstrip()
            + f") is calibrated for {width}x{height} px: expected ({height}, {width}[, C]); for a resized image use "
            "Camera.resized"
        )
    if mask is None:
        mask = np.ones((height, width), bool)
    mask = np.asarray(mask, bool)
    if mask.shape != (height, width):
        raise ValueError(f"the mask has shape {mask.shape}, the image ({height}, {width})")
    map_x, map_y = radial_map(camera, size)
    flat = img.reshape(height, width, -1)
    finite = np.isfinite(map_x) & np.isfinite(map_y)
    x = np.where(finite, map_x, -2.0)
    y = np.where(finite, map_y, -2.0)
    if nearest:
        col, row = np.floor(x + 0.5).astype(np.int64), np.floor(y + 0.5).astype(np.int64)
        inside = finite & (col >= 0) & (col < width) & (row >= 0) & (row < height)
        col, row = np.clip(col, 0, width - 1), np.clip(row, 0, height - 1)
        valid = inside & mask[row, col]
        out = np.where(valid[..., None], flat[row, col], 0).astype(img.dtype)
    else:
        col0, row0 = np.floor(x), np.floor(y)
        fx, fy = x - col0, y - row0
        col0, row0 = col0.astype(np.int64), row0.astype(np.int64)
        valid = finite.copy()
        acc = np.zeros(map_x.shape + (flat.shape[-1],), np.float64)
        for dr, dc, weight in (
            (0, 0, (1 - fy) * (1 - fx)),
            (0, 1, (1 - fy) * fx),
            (1, 0, fy * (1 - fx)),
            (1, 1, fy * fx),
        ):
            row, col = row0 + dr, col0 + dc
            inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
            row, col = np.clip(row, 0, height - 1), np.clip(col, 0, width - 1)
            # A tap of weight 0 (the sample on a pixel row or column) needs no pixel.
            valid &= (weight == 0) | (inside & mask[row, col])
            acc += weight[..., None] * flat[row, col]
        dtype = img.dtype if np.issubdtype(img.dtype, np.floating) else np.float32
        out = np.where(valid[..., None], acc, 0).astype(dtype)
    return out.reshape(out.shape[:2] + img.shape[2:]), valid
