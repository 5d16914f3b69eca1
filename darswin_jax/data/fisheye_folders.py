"""Native fisheye folders: images taken through a calibrated camera, with depth along each pixel's ray
(docs/data.md#native-fisheye-folders).

Layout of a folder:

    images/NAME.png|.jpg|.jpeg     the camera's images, as it took them
    depth/NAME.exr|.npy            metres along the ray (0 or inf: no measurement; NaN or < 0: an error)
    depth/NAME.png                 16-bit, `depth_scale` units per metre (folder.json; default 1000: millimetres;
                                   256 for KITTI-style maps), 0 = no measurement (sparse LiDAR works)
    calib.yaml|.yml|.json|.xml     one calibration for the whole folder, or
    calib/NAME.yaml|.yml|.json|.xml   one per image (as WoodScape ships them); per image wins where both exist
    folder.json                    optional settings: {"depth_scale": 256, "fov_deg": 185}

Depth is the distance along the ray, as in the built-in data (a z-depth map converts as d = z · |ray| / ray_z for
the pixel's ray, `Camera.unproject`). `fov_deg` is the camera's own field of view: pixels past it are masked (the
black rim of a lens whose image circle is smaller than its calibrated curve).

Each image reaches the model through its own camera (`render_view`): the model's FOV circle is laid through the
camera's radial lens, each model pixel's ray is projected exactly into the original image (non-radial terms
included), RGB is area-filtered and bilinear, depth is the valid measurement nearest to the pixel's ray within the
pixel's footprint (never a blend: every output depth is one of the input measurements), and pixels outside the
sensor, past the camera's FOV or without a measurement are masked. The batch's lens is the image's own.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import types
from pathlib import Path

import cv2
import numpy as np

from darswin_jax import lens
from darswin_jax.camera import Camera, read_calibration
from darswin_jax.data.common import MAX_DEPTH, cache_dir
from darswin_jax.data.folders import (
    FolderSource,
    SkipOrRaise,
    read_depth,
    read_depth_png,
    read_rgb,
    save_checks,
    warn_skipped,
)
from darswin_jax.data.split import indices_of_split

__all__ = [
    "DEFAULT_DEPTH_SCALE",
    "FisheyeFolderSource",
    "SETTINGS_FILE",
    "is_fisheye_folder",
    "native_batches",
    "nearest_measurement",
    "read_folder_depth",
    "render_view",
    "view_rays",
]

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".exr", ".npy", ".png")
CALIB_EXTS = (".yaml", ".yml", ".json", ".xml")
SETTINGS_FILE = "folder.json"
SETTINGS = ("depth_scale", "fov_deg")
DEFAULT_DEPTH_SCALE = 1000.0  # 16-bit PNG units per metre: millimetres


class FisheyeFileError(ValueError):
    """A file of a fisheye folder is missing, unreadable or inconsistent (the message names the file)."""


def is_fisheye_folder(root: str | os.PathLike) -> bool:
    """True when `root` holds the native fisheye layout: images/ and depth/ with calib.* or calib/."""
    root = Path(root)
    has_calib = (root / "calib").is_dir() or any((root / f"calib{e}").is_file() for e in CALIB_EXTS)
    return (root / "images").is_dir() and (root / "depth").is_dir() and has_calib


def read_settings(root: Path) -> dict:
    """folder.json's settings with their defaults; ValueError naming the file for an unknown or bad entry."""
    path = root / SETTINGS_FILE
    settings = {"depth_scale": DEFAULT_DEPTH_SCALE, "fov_deg": None}
    if not path.is_file():
        return settings
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise FisheyeFileError(f"{path}: corrupt JSON ({err})") from None
    if not isinstance(data, dict) or set(data) - set(SETTINGS):
        raise FisheyeFileError(f"{path}: expected an object with {', '.join(SETTINGS)}, got {data!r}")
    for key in data:
        value = data[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise FisheyeFileError(f"{path}: {key} must be a positive number, got {value!r}")
        if key == "fov_deg" and not value < 360:
            raise FisheyeFileError(f"{path}: fov_deg must lie below 360, got {value!r}")
        settings[key] = float(value)
    return settings


def read_folder_depth(path: str | os.PathLike, depth_scale: float = DEFAULT_DEPTH_SCALE) -> np.ndarray:
    """A fisheye folder's depth file → (H, W) float32 metres along the ray, 0 where there is no measurement.

    EXR / npy hold metres (inf, 0 and negative zero mean no measurement; NaN or negative values are errors);
    a PNG is single-channel 16-bit at `depth_scale` units per metre, 0 = no measurement."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        depth = read_depth(path, allow_inf=True)  # errors name the file
        return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    return read_depth_png(path, depth_scale, error=FisheyeFileError)


# ---------------------------------------------------------------------------------------------------------------------
def _view_grid(size: int, roll_deg: float, flip: bool) -> tuple[np.ndarray, np.ndarray]:
    """The model image's normalised (u, v) (corner centres at ±1) seen from the unaugmented view: the output is that
    view turned counter-clockwise (as displayed) by roll_deg about its centre, then mirrored left-right if flip."""
    t = np.linspace(-1.0, 1.0, size)
    v, u = np.meshgrid(t, t, indexing="ij")
    if flip:
        u = -u
    a = math.radians(roll_deg)
    c, s = math.cos(a), math.sin(a)
    return c * u - s * v, s * u + c * v


def view_rays(camera: Camera, *, size: int = 64, fov_deg: float = lens.DEFAULT_FOV_DEG, roll_deg=0.0, flip=False):
    """The unit rays (size, size, 3) in the camera frame (x right, y down, z forward) of the model image through
    `camera`'s radial lens (its fov_deg circle inscribed), their incidence angles θ and the inside-circle mask."""
    curve = camera.lens
    curve.check(fov_deg)
    r_rim = float(curve.radius_np(np.float64(math.radians(fov_deg) / 2)))
    u, v = _view_grid(size, roll_deg, flip)
    r = np.hypot(u, v)
    inside = r <= 1.0
    theta = curve.angle_np(np.minimum(r, 1.0) * r_rim)
    safe = np.where(r > 0, r, 1.0)
    cos_phi, sin_phi = np.where(r > 0, u / safe, 1.0), np.where(r > 0, v / safe, 0.0)
    st = np.sin(theta)
    return np.stack([st * cos_phi, st * sin_phi, np.cos(theta)], axis=-1), theta, inside


def nearest_measurement(depth: np.ndarray, uv: np.ndarray, radius: float, ok: np.ndarray) -> np.ndarray:
    """For each (u, v) px of `uv` (..., 2) where `ok`, the measured depth (> 0) nearest to it within `radius` px
    (0 where there is none): a copy of one measurement, never a blend of several."""
    h, w = depth.shape
    out = np.zeros(uv.shape[:-1], np.float32)
    x, y = np.where(ok, uv[..., 0], 0.0), np.where(ok, uv[..., 1], 0.0)
    col, row = np.floor(x + 0.5).astype(np.int64), np.floor(y + 0.5).astype(np.int64)
    inside = ok & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    near = depth[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)]
    # The nearest pixel is within √2/2 px: where it is measured, it is the nearest measurement.
    first = inside & (near > 0)
    out[first] = near[first]
    rest = np.nonzero(ok & ~first)
    k = int(math.ceil(radius))
    if rest[0].size and k >= 1:
        dy, dx = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
        dy, dx = dy.reshape(-1), dx.reshape(-1)
        rows, cols = row[rest][:, None] + dy, col[rest][:, None] + dx
        d2 = (cols - x[rest][:, None]) ** 2 + (rows - y[rest][:, None]) ** 2
        valid = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w) & (d2 <= radius * radius)
        values = depth[np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)]
        valid &= values > 0
        best = np.argmin(np.where(valid, d2, np.inf), axis=1)
        pick = np.take_along_axis(values, best[:, None], 1)[:, 0]
        found = np.take_along_axis(valid, best[:, None], 1)[:, 0]
        out[rest] = np.where(found, pick, 0.0)
    return out


def render_view(
    rgb: np.ndarray,
    depth: np.ndarray | None,
    camera: Camera,
    *,
    size: int = 64,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    max_depth: float = MAX_DEPTH,
    roll_deg: float = 0.0,
    flip: bool = False,
    camera_fov_deg: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An image taken by `camera` → the model's (size, size) view of it through the camera's own radial lens: rgb
    (S, S, 3) float32 in [0, 1], depth (S, S) float32 m (0 where invalid), mask (S, S) bool.

    The model's fov_deg circle (θ = FOV/2 at the rim, corner pixel centres at ±1) is laid through the camera's lens;
    each model pixel's ray is projected exactly into the original image (`Camera.project`, non-radial terms
    included). RGB: area-averaged to about the model's resolution, then bilinear. Depth (metres along the ray, 0 =
    no measurement): the measurement nearest to where the ray lands, within the model pixel's footprint (half its
    diagonal; `nearest_measurement`). Pixels outside the image, past `camera_fov_deg` (the camera's own FOV, when
    given) or outside the circle are black and masked; the mask is also False where no measurement was found or the
    depth exceeds max_depth. roll_deg and flip turn the view about the optical axis and mirror it (augmentation:
    the lens is radially symmetric, so the view stays that lens' image)."""
    width, height = camera._need_size("render_view")
    rgb = np.asarray(rgb)
    if rgb.shape[:2] != (height, width):
        raise ValueError(
            f"the image is {rgb.shape[1]}x{rgb.shape[0]} px, its camera is calibrated for {width}x{height}"
        )
    rays, theta, inside = view_rays(camera, size=size, fov_deg=fov_deg, roll_deg=roll_deg, flip=flip)
    uv = camera.project(rays)
    ok = inside & np.all(np.isfinite(uv), axis=-1)
    ok &= camera.in_image(np.where(np.isfinite(uv), uv, -1.0))
    if camera_fov_deg is not None:
        ok &= theta <= math.radians(camera_fov_deg) / 2
    # Original px per model pixel (the model view is a uniform scaling of the radial camera's image).
    r_rim = float(camera.lens.radius_np(np.float64(math.radians(fov_deg) / 2)))
    step = camera.focal_px * r_rim * 2 / (size - 1) * max(camera.scale_xy)
    src = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    kx = ky = 1.0
    if step > 1:
        small = cv2.resize(
            src, (max(1, round(width / step)), max(1, round(height / step))), interpolation=cv2.INTER_AREA
        )
        kx, ky = small.shape[1] / width, small.shape[0] / height
        src = small
    map_x = np.where(ok, (uv[..., 0] + 0.5) * kx - 0.5, -10).astype(np.float32)
    map_y = np.where(ok, (uv[..., 1] + 0.5) * ky - 0.5, -10).astype(np.float32)
    out_rgb = cv2.remap(src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out_rgb = np.where(ok[..., None], np.clip(out_rgb, 0.0, 1.0), 0.0).astype(np.float32)
    if depth is None:
        return out_rgb, np.zeros((size, size), np.float32), np.zeros((size, size), bool)
    depth = np.asarray(depth, np.float32)
    if depth.shape != (height, width):
        raise ValueError(f"the depth map is {depth.shape[1]}x{depth.shape[0]} px, its image {width}x{height}")
    out_depth = nearest_measurement(depth, uv, max(step, 1.0) * math.sqrt(0.5), ok)
    mask = ok & (out_depth > 0) & (out_depth <= max_depth)
    return out_rgb, np.where(mask, out_depth, 0.0).astype(np.float32), mask


# ---------------------------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Entry:
    name: str
    image: Path
    depth: Path
    calib: Path
    root: int  # index of its folder


class FisheyeFolderSource(SkipOrRaise):
    """Images of one or several native fisheye folders (module docstring), each with its camera.

    `names`, `key`, `split_indices(split)`, `load(i)` → (RGB (H, W, 3) uint8, depth (H, W) float32 m, 0 = none) as
    every source; `camera(i)` the image's `Camera`, `camera_label(i)` its name (a folder's calibration or the
    per-image camera's name), `sample(i, ...)` its model view (`render_view`) and lens. The split is seeded (85 / 15)
    and kept in a manifest as for panorama folders. Every image, depth map and calibration is checked when the
    folder opens (`validate`): an unknown calibration format, a missing field, a lens that folds inside `fov_deg` (the
    model's FOV), a calibration for another image size, a depth map of another size or an unreadable file is an
    error naming the file, or with on_error="skip" the image is left out with one warning (`skipped`)."""

    native = True  # each sample comes through its own camera, with its own lens (no ξ is drawn)

    def __init__(
        self,
        roots,
        *,
        split_seed: int = 0,
        test_fraction: float = 0.15,
        on_error: str = "raise",
        validate: bool = True,
        fov_deg: float = lens.DEFAULT_FOV_DEG,
        manifest: str | os.PathLike | None = None,
        cache: str | os.PathLike | None = None,
        progress: bool = True,
    ):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        roots = [roots] if isinstance(roots, (str, os.PathLike)) else list(roots)
        self.roots = [Path(r).expanduser().resolve() for r in roots]
        for r in self.roots:
            if not r.is_dir():
                raise FileNotFoundError(f"fisheye folder not found: {r}")
            if not is_fisheye_folder(r):
                raise FileNotFoundError(
                    f"{r} is not a fisheye folder (needs images/, depth/ and calib.yaml|yml|json|xml or calib/)"
                )
        self.on_error, self.fov_deg = on_error, float(fov_deg)
        self.layout = "fisheye"
        self.skipped: dict[str, str] = {}
        self.settings = [read_settings(r) for r in self.roots]
        tags = [r.name for r in self.roots]
        tags = tags if len(set(tags)) == len(tags) else [f"{i}-{t}" for i, t in enumerate(tags)]
        self._tags = tags
        entries = []
        for i, root in enumerate(self.roots):
            entries += self._entries(i, root, tags[i] + "/" if len(self.roots) > 1 else "")
        self._cameras: dict[Path, Camera | Exception] = {}
        self._sized: dict[tuple[Path, tuple[int, int]], Camera] = {}
        if validate:
            entries = self._validate(entries, cache, progress)
        if self.skipped:
            warn_skipped(self.skipped, f"images of {', '.join(map(str, self.roots))}")
        if not entries:
            raise FileNotFoundError(f"no usable images in {', '.join(map(str, self.roots))}")
        entries.sort(key=lambda e: e.name)
        self._entries_list = entries
        self.names = [e.name for e in entries]
        if manifest is not None and len(self.roots) > 1:
            raise ValueError("a manifest= file holds one folder's split: give none for several folders")
        # Each folder is split on its own (and keeps its own manifest), so that it has the same test images opened
        # alone or beside others: a model trained on several folders is scored on one without leakage.
        self.splits = {"train": [], "test": []}
        self.manifests = []
        for i, root in enumerate(self.roots):
            prefix = tags[i] + "/" if len(self.roots) > 1 else ""
            own = [e.name[len(prefix) :] for e in entries if e.root == i]
            if not own:
                continue
            skipped = {k[len(prefix) :]: v for k, v in self.skipped.items() if k.startswith(prefix)}
            shim = types.SimpleNamespace(names=own, skipped=skipped, root=root, layout="fisheye")
            path = manifest
            if path is None:
                digest = hashlib.sha1(str(root).encode()).hexdigest()[:16]
                path = cache_dir(cache) / "folders" / f"fisheye-{root.name}-{digest}-seed{split_seed}.json"
            # The panorama folders' manifest logic (kept fixed when files are added).
            split = FolderSource._load_or_write_manifest(shim, path, cache, split_seed, test_fraction)
            self.manifests.append(shim.manifest)
            for key in ("train", "test"):
                self.splits[key] += [prefix + n for n in split[key]]
        self.root = self.roots[0]
        stamps = [[f.stat().st_size, f.stat().st_mtime_ns] for e in entries for f in (e.image, e.depth, e.calib)]
        blob = json.dumps(
            {"roots": list(map(str, self.roots)), "names": self.names, "splits": self.splits, "files": stamps,
             "settings": self.settings},
            sort_keys=True,
        )  # fmt: skip
        self.key = f"fisheye-{'+'.join(tags)}-{hashlib.sha1(blob.encode()).hexdigest()[:16]}"

    # --- discovery and checks -------------------------------------------------------------------------------------
    def _entries(self, index: int, root: Path, prefix: str) -> list[_Entry]:
        folder_calib = [root / f"calib{e}" for e in CALIB_EXTS if (root / f"calib{e}").is_file()]
        if len(folder_calib) > 1:
            raise FisheyeFileError(f"{root}: several folder calibrations {[p.name for p in folder_calib]}: keep one")
        per_image = root / "calib"
        out = []
        images: dict[str, Path] = {}
        for p in sorted((root / "images").iterdir()):
            if p.suffix.lower() not in IMAGE_EXTS:
                continue
            if p.stem in images:
                raise FisheyeFileError(
                    f"two images named {p.stem!r} in {root / 'images'}: {images[p.stem].name}, {p.name}"
                )
            images[p.stem] = p
        if not images:
            raise FileNotFoundError(f"no images (.png, .jpg) in {root / 'images'}")
        depth_files, calib_files = _by_stem(root / "depth", DEPTH_EXTS), _by_stem(per_image, CALIB_EXTS)
        for stem, image in images.items():
            name = prefix + stem
            depths, calibs = depth_files.get(stem, []), calib_files.get(stem, [])
            if len(depths) != 1:
                what = "no depth file" if not depths else f"several depth files {[p.name for p in depths]}"
                self._problem(name, f"image {image}: {what} in {root / 'depth'}", FileNotFoundError)
                continue
            if len(calibs) > 1:
                self._problem(name, f"image {image}: several calibrations {[p.name for p in calibs]}", FisheyeFileError)
                continue
            calib = calibs[0] if calibs else folder_calib[0] if folder_calib else None
            if calib is None:
                self._problem(
                    name, f"image {image}: no calibration ({per_image}/{stem}.yaml|json or {root}/calib.yaml)",
                    FileNotFoundError,
                )  # fmt: skip
                continue
            out.append(_Entry(name, image, depths[0], calib, index))
        return out

    def _validate(self, entries: list[_Entry], cache, progress: bool) -> list[_Entry]:
        """Decode every image and depth map once and check them against their calibrations (the bad ones raised or
        skipped); images that passed before with the same files (sizes, modification times) and settings are
        remembered in the cache and not decoded again (their calibrations are still read and checked)."""
        from darswin_jax._progress import Progress

        digest = hashlib.sha1("\n".join(map(str, self.roots)).encode()).hexdigest()[:16]
        record = cache_dir(cache) / "folders" / f"fisheye-{'+'.join(self._tags)}-{digest}-checked.json"
        try:
            passed = json.loads(record.read_text()) if record.exists() else {}
        except ValueError:
            passed = {}  # an unreadable record only costs a re-check
        checked: dict[str, list] = {}
        bar = Progress(len(entries), desc=f"checking {', '.join(self._tags)}", unit="image", disable=not progress)
        kept = []
        for e in entries:
            stamp = [v for f in (e.image, e.depth, e.calib) for v in (f.stat().st_size, f.stat().st_mtime_ns)]
            stamp.append(self.settings[e.root]["depth_scale"])
            try:
                if passed.get(str(e.image)) == stamp:
                    self._read_camera(e.calib)
                else:
                    self._check(e)
                checked[str(e.image)] = stamp
                kept.append(e)
            except (ValueError, FileNotFoundError) as err:
                self._problem(e.name, str(err), type(err))
            bar.update(1)
        bar.close()
        save_checks(record, checked, passed)
        return kept

    def _read_camera(self, path: Path) -> Camera:
        if path not in self._cameras:
            try:
                camera = read_calibration(path)
                try:
                    camera.lens.check(self.fov_deg)
                except ValueError as err:
                    raise FisheyeFileError(
                        f"{path}: the lens folds inside the model's {self.fov_deg:g}° field of view ({err})"
                    ) from None
                self._cameras[path] = camera
            except (ValueError, FileNotFoundError) as err:
                self._cameras[path] = err
        got = self._cameras[path]
        if isinstance(got, Exception):
            raise got
        return got

    def _camera_for(self, e: _Entry, image_size: tuple[int, int] | None = None) -> Camera:
        camera = self._read_camera(e.calib)
        if camera.image_size is None:  # an OpenCV file holding K and D only: the image's own size
            if image_size is None:
                image_size = _image_size(e.image)
            key = (e.calib, image_size)
            if key not in self._sized:
                self._sized[key] = camera.with_image_size(image_size)
            return self._sized[key]
        return camera

    def _check(self, e: _Entry) -> None:
        rgb, depth = self._read(e)
        h, w = rgb.shape[:2]
        camera = self._camera_for(e, (w, h))
        if camera.image_size != (w, h):
            cw, ch = camera.image_size
            raise FisheyeFileError(f"{e.calib}: the calibration is for {cw}x{ch} px, the image {e.image} is {w}x{h}")

    def _read(self, e: _Entry) -> tuple[np.ndarray, np.ndarray]:
        rgb = read_rgb(e.image)
        depth = read_folder_depth(e.depth, self.settings[e.root]["depth_scale"])
        if depth.shape != rgb.shape[:2]:
            raise FisheyeFileError(
                f"size mismatch: {e.depth} is {depth.shape[1]}x{depth.shape[0]}, its image {e.image} is "
                f"{rgb.shape[1]}x{rgb.shape[0]}"
            )
        return rgb, depth

    # --- the source interface -------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.names)

    def split_indices(self, split: str) -> np.ndarray:
        return indices_of_split(self.names, self.splits, split)

    def _entry(self, index: int) -> _Entry:
        if not 0 <= index < len(self.names):
            raise IndexError(f"image index {index} out of range [0, {len(self.names)})")
        return self._entries_list[int(index)]

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Image `index`: RGB (H, W, 3) uint8 and depth (H, W) float32 metres along the ray (0 = no measurement)."""
        return self._read(self._entry(index))

    def camera(self, index: int) -> Camera:
        return self._camera_for(self._entry(index))

    def camera_fov_deg(self, index: int) -> float | None:
        return self.settings[self._entry(index).root]["fov_deg"]

    def camera_label(self, index: int) -> str:
        """The image's camera: its calibration's camera name (else the calibration file's stem), prefixed by the
        folder's name when several folders are open."""
        e = self._entry(index)
        own = self.camera(index).name or self._tags[e.root]
        return f"{self._tags[e.root]}/{own}" if len(self.roots) > 1 and own != self._tags[e.root] else own

    def lens_group(self, index: int) -> str:
        """The lens family of the image's camera: a batch holds one family (its lenses stack into one batch)."""
        return type(self.camera(index).lens).__name__

    def sample(self, index: int, *, size=64, fov_deg=lens.DEFAULT_FOV_DEG, max_depth=MAX_DEPTH, roll_deg=0.0,
               flip=False):  # fmt: skip
        """(rgb, depth, mask, lens): image `index` in the model's view through its own camera (`render_view`)."""
        rgb, depth = self.load(index)
        camera = self.camera(index)
        try:
            view = render_view(
                rgb, depth, camera, size=size, fov_deg=fov_deg, max_depth=max_depth, roll_deg=roll_deg, flip=flip,
                camera_fov_deg=self.camera_fov_deg(index),
            )  # fmt: skip
        except ValueError as err:
            raise ValueError(f"image {self._entry(index).image}: {err}") from None
        return (*view, camera.lens)


def _by_stem(directory: Path, exts) -> dict[str, list[Path]]:
    """{stem: files} of `directory`'s files with one of `exts` (none when it does not exist)."""
    out: dict[str, list[Path]] = {}
    if directory.is_dir():
        for p in sorted(directory.iterdir()):
            if p.suffix.lower() in exts and p.is_file():
                out.setdefault(p.stem, []).append(p)
    return out


def _image_size(path: Path) -> tuple[int, int]:
    rgb = read_rgb(path)
    return rgb.shape[1], rgb.shape[0]


def native_batches(
    source,
    split: str = "test",
    *,
    batch_size: int = 8,
    limit: int | None = None,
    size: int = 64,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    max_depth: float = MAX_DEPTH,
    progress=None,
) -> dict[str, list[dict[str, np.ndarray]]]:
    """{camera label: batches} of a native source's `split` (the first `limit` images of it, all by default), each
    image in its camera's view, unaugmented, with its own lens: batch keys image (normalised), depth, mask, xi (a lens
    batch of one family) and index. A camera whose images' lenses are of several families gets one group each."""
    from darswin_jax.data.common import normalize_rgb

    indices = list(source.split_indices(split))[: limit if limit is not None else None]
    groups: dict[str, list[int]] = {}
    for i in indices:
        groups.setdefault(source.camera_label(i), []).append(int(i))
    out: dict[str, list[dict[str, np.ndarray]]] = {}
    for label, members in groups.items():
        by_family: dict[str, list[int]] = {}
        for i in members:
            by_family.setdefault(source.lens_group(i), []).append(i)
        for family, ids in by_family.items():
            key = label if len(by_family) == 1 else f"{label} ({family})"
            batches = []
            for start in range(0, len(ids), batch_size):
                part = ids[start : start + batch_size]
                views = [source.sample(i, size=size, fov_deg=fov_deg, max_depth=max_depth) for i in part]
                batches.append(
                    {
                        "image": normalize_rgb(np.stack([v[0] for v in views])),
                        "depth": np.stack([v[1] for v in views]),
                        "mask": np.stack([v[2] for v in views]),
                        "xi": lens.stack_lenses([v[3] for v in views]),
                        "index": np.asarray(part),
                    }
                )
                if progress is not None:
                    progress.update(len(part))
            out[key] = batches
    return out
