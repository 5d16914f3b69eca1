"""An OpenCV fisheye calibration (`cv2.fisheye.calibrate`: K and D = k1..k4, as `cv2.FileStorage` writes them in
YAML, JSON or XML) read from its file and turned into a lens, the photo's centre and its focal length."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from darswin_jax.lens import KannalaBrandt, host_lens, lens_shape

__all__ = ["OpenCVCalibration", "lens_from_opencv", "open_filestorage", "read_opencv_calibration"]


# The names cv2.fisheye samples, calibration tools and ROS camera_info files store K, D and the image size under.
_K_KEYS = ("K", "camera_matrix", "cameraMatrix", "intrinsics")
_D_KEYS = ("D", "distortion_coefficients", "dist_coeffs", "distCoeffs", "distortion")
_SIZE_KEYS = ("image_size", "imageSize", "resolution")
_WIDTH_KEYS = ("image_width", "imageWidth", "width")
_HEIGHT_KEYS = ("image_height", "imageHeight", "height")
# A FOV that the calibrated curve would fold inside is cut this fraction below the fold (where the inverse is
# still exact, see KannalaBrandt.check).
_FOLD_MARGIN = 1e-2


class OpenCVCalibration(NamedTuple):
    """An OpenCV fisheye calibration as a lens, its image circle and centre."""

    lens: KannalaBrandt
    focal_px: float  # f = (fx + fy) / 2: a ray at θ lands f · θ_d(θ) px from the centre
    centre_xy: tuple[float, float]  # (cx, cy) px, OpenCV's convention: x = column, y = row, pixel centres at integers
    image_size: tuple[int, int]  # (width, height) px
    circle_px: float  # radius of the largest circle about the centre that stays inside the image
    fov_deg: float  # 2 θ at that circle, or cut below the fold when the curve folds inside it


def _read_node(node) -> np.ndarray | None:
    """A cv2.FileNode (matrix, number or nested sequence) as a float64 array; None when empty."""
    if node.empty() or node.isNone():
        return None
    if node.isSeq():
        items = [_read_node(node.at(i)) for i in range(node.size())]
        return np.asarray([np.ravel(v) for v in items if v is not None], np.float64).reshape(-1)
    if node.isMap():
        mat = node.mat()
        return None if mat is None else np.asarray(mat, np.float64)
    return np.asarray(node.real(), np.float64)


def open_filestorage(path: str):
    """`cv2.FileStorage(path)` for reading; a file its parser rejects is a ValueError naming the file and the line
    where the parser says (cv2 raises a bare SystemError whose context holds its cv2.error)."""
    import re

    import cv2

    try:
        return cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    except Exception as err:
        cause = err.__cause__ or err.__context__ or err
        text = str(cause)
        kind = re.search(r"persistence_(\w+)\.cpp", text)
        parser = {"yml": "YAML", "xml": "XML", "json": "JSON"}.get(kind.group(1), "") if kind else ""
        where = re.search(r"\((\d+)\): ([^'\n]+)", text)
        if where:
            raise ValueError(
                f"{path}: corrupt or unknown calibration file: line {where.group(1)}: {where.group(2).strip()} "
                f"(OpenCV's {parser or 'file'} parser; expected OpenCV YAML, JSON or XML, or a lens spec)"
            ) from None
        raise ValueError(f"{path}: corrupt or unknown calibration file (OpenCV's parser: {text.strip()})") from None


def read_opencv_calibration(path) -> dict[str, np.ndarray | tuple[int, int] | None]:
    """K (3, 3), D and the image size (width, height) or None from a YAML / JSON / XML file as `cv2.FileStorage`
    writes it (keys K / camera_matrix, D / distortion_coefficients, image_size or image_width + image_height)."""
    import os

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"calibration file {path} does not exist")
    fs = open_filestorage(path)
    try:
        if not fs.isOpened():
            raise ValueError(f"{path}: cv2.FileStorage cannot read it (expected OpenCV YAML, JSON or XML)")
        keys = list(fs.root().keys())

        def find(names, what):
            for name in names:
                if name in keys:
                    value = _read_node(fs.getNode(name))
                    if value is not None:
                        return value
            if what:
                raise ValueError(f"{path}: no {what} (looked for {', '.join(names)}; the file has {', '.join(keys)})")
            return None

        k = find(_K_KEYS, "camera matrix")
        d = find(_D_KEYS, "distortion coefficients")
        size = find(_SIZE_KEYS, None)
        if size is None:
            width, height = find(_WIDTH_KEYS, None), find(_HEIGHT_KEYS, None)
            size = None if width is None or height is None else np.array([width, height]).reshape(-1)
    finally:
        fs.release()
    if k.size != 9:
        raise ValueError(f"{path}: the camera matrix must have 9 entries (3 x 3), got {k.size}")
    if size is not None and size.size != 2:
        raise ValueError(f"{path}: the image size must be (width, height), got {size.tolist()}")
    return {"K": k.reshape(3, 3), "D": d, "image_size": None if size is None else tuple(int(v) for v in size)}


def lens_from_opencv(K, D=None, image_size=None, *, max_asymmetry: float = 0.02) -> OpenCVCalibration:
    """The lens, focal length, centre, image circle and FOV of an OpenCV fisheye calibration.

    K: the (3, 3) camera matrix, D: the 4 coefficients k1..k4 of `cv2.fisheye` (any of the shapes OpenCV uses),
    image_size: (width, height) px as OpenCV gives it. Or K the path of a YAML / JSON file written by
    `cv2.FileStorage` holding them (`read_opencv_calibration`); an image_size given here replaces the file's.
    A radial lens has one focal length: fx and fy (and the skew) may differ by `max_asymmetry` of it at most.
    The FOV is that of the largest circle about (cx, cy) inside the image; where the calibrated polynomial folds
    inside that circle (it was fitted on fewer angles), the FOV is cut just below the fold, with a warning.
    """
    import os
    import warnings

    if isinstance(K, (str, os.PathLike)):
        if D is not None:
            raise ValueError("lens_from_opencv: give either a calibration file or K and D, not both")
        stored = read_opencv_calibration(K)
        K, D = stored["K"], stored["D"]
        image_size = stored["image_size"] if image_size is None else image_size
    if D is None:
        raise ValueError("lens_from_opencv needs the distortion coefficients D (k1..k4)")
    if image_size is None:
        raise ValueError(
            "the calibration gives no image size: it needs image_size: [width, height] (or image_width and "
            "image_height) in px, or pass image_size=(width, height)"
        )
    k_mat = np.asarray(K, np.float64)
    if k_mat.shape != (3, 3) or not np.all(np.isfinite(k_mat)):
        raise ValueError(f"the camera matrix K must be a finite 3 x 3 matrix, got shape {k_mat.shape}")
    fx, fy, skew, cx, cy = k_mat[0, 0], k_mat[1, 1], k_mat[0, 1], k_mat[0, 2], k_mat[1, 2]
    if not (fx > 0 and fy > 0) or np.any(k_mat[1, 0] != 0) or not np.allclose(k_mat[2], [0, 0, 1]):
        raise ValueError(f"K is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0: {k_mat}")
    focal = (fx + fy) / 2
    if abs(fx - fy) > max_asymmetry * focal or abs(skew) > max_asymmetry * focal:
        raise ValueError(
            f"fx = {fx:g}, fy = {fy:g}, skew {skew:g}: the lens is not radially symmetric within {max_asymmetry:g} "
            "of its focal length (raise max_asymmetry to accept it)"
        )
    size = np.asarray(image_size)
    if size.shape != (2,) or not np.all(size >= 1) or not np.all(size == np.round(size)):
        raise ValueError(f"image_size must be (width, height) in px, got {image_size!r}")
    width, height = int(size[0]), int(size[1])
    curve = KannalaBrandt.from_coeffs(D)
    if lens_shape(curve) != ():
        raise ValueError("lens_from_opencv takes one calibration: D must hold 4 coefficients")
    curve = host_lens(curve)
    # The image spans [-0.5, W - 0.5] x [-0.5, H - 0.5] with pixel centres at integers.
    circle = min(cx + 0.5, cy + 0.5, width - 0.5 - cx, height - 0.5 - cy)
    if not circle > 0:
        raise ValueError(f"the principal point ({cx:g}, {cy:g}) lies outside the {width} x {height} image")
    limit = curve.max_angle() * (1 - _FOLD_MARGIN)  # a fold, or the 360 deg a FOV cannot reach
    if circle / focal < float(curve.radius_np(np.float64(limit))):
        theta = float(curve.angle_np(np.float64(circle / focal)))
    else:
        theta = limit
        fold_fov = 2 * math.degrees(curve.max_angle())  # the number lens.check's error names
        warnings.warn(
            f"the calibrated curve {curve!r} folds (or reaches 180 deg) at a {fold_fov:.4g} deg field of view, inside "
            f"the image circle ({circle:g} px): the FOV is cut to {2 * math.degrees(theta):.4g} deg, "
            f"{_FOLD_MARGIN:.0%} below it",
            stacklevel=2,
        )
    fov = 2 * math.degrees(theta)
    curve.check(fov)
    return OpenCVCalibration(curve, float(focal), (float(cx), float(cy)), (width, height), float(circle), fov)
