"""Real panorama folders: the published code's layout and a plain rgb/ + depth/ layout.

Layouts:
- "published" (the Matterport3D-derived data of the published code): RGB PNGs anywhere below the root whose
  name
  contains "emission", e.g. `1LXtFkjw3qL/85_spherical_1_emission_center_0.png`, with the metric depth as EXR
  beside each one, at the same path with "emission" → "depth" and ".png" → ".exr".
- "plain": `rgb/NAME.png|.jpg|.jpeg` and `depth/NAME.exr|.png|.npy`; a depth PNG is 16-bit millimetres (0 =
  missing),
  an EXR or .npy holds metres.
Panoramas are equirectangular, W = 2H. Depth > 8 m is kept and made invalid by the fisheye mask; NaN is an
error, and so is inf unless `allow_inf=True` (then inf counts as far, i.e. invalid).

Every problem (a missing partner file, an unreadable or corrupt file, mismatched or non-2:1 sizes, NaN/inf
depth) raises an error naming the file, or with `on_error="skip"` the panorama is left out with a warning and
counted in `skipped`. The seeded 85/15 split is written to a JSON manifest (default under the cache dir) and
reused from it.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import cv2
import numpy as np

from darswin_jax._atomic import atomic_path
from darswin_jax.data.common import cache_dir, load_npy
from darswin_jax.data.split import indices_of_split, split_names

__all__ = ["FolderSource", "read_depth", "read_rgb", "LAYOUTS"]

LAYOUTS = ("auto", "published", "plain")
_RGB_EXTS = (".png", ".jpg", ".jpeg")
_DEPTH_EXTS = (".exr", ".png", ".npy")
# EXR channel names that hold depth, in order of preference; a single-channel file may use any name.
_EXR_DEPTH_CHANNELS = ("Z", "Y", "depth", "D", "R", "RGB", "RGBA")


class PanoramaFileError(ValueError):
    """A panorama file is missing, unreadable or holds bad data (the message names the file)."""


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An RGB image file → (H, W, 3) uint8 (cv2 decodes PNG/JPEG; 16-bit PNGs are reduced to 8 bits)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"RGB file not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise PanoramaFileError(f"cannot decode RGB image {path} (unreadable or corrupt)")
    return np.ascontiguousarray(img[..., ::-1])


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            channels = {name: np.asarray(ch.pixels) for name, ch in f.channels().items()}
    except Exception as err:  # OpenEXR raises RuntimeError on corrupt input
        raise PanoramaFileError(f"cannot read EXR depth {path}: {err}") from None
    if len(channels) == 1:
        data = next(iter(channels.values()))
    else:
        name = next((c for c in _EXR_DEPTH_CHANNELS if c in channels), None)
        if name is None:
            raise PanoramaFileError(
                f"EXR depth {path} has channels {sorted(channels)}; expected one channel or one of "
                f"{_EXR_DEPTH_CHANNELS}"
            )
        data = channels[name]
    if data.ndim == 3:
        data = data[..., 0]  # depth repeated in R, G, B
    return data.astype(np.float32)


def warn_skipped(skipped: dict, what: str) -> None:
    """One warning for the files `on_error="skip"` left out of a source (the first five named), at its caller's
    caller (the code that opened the source)."""
    warnings.warn(
        f"skipped {len(skipped)} {what}: "
        + "; ".join(f"{k}: {v}" for k, v in list(skipped.items())[:5])
        + (" ..." if len(skipped) > 5 else ""),
        stacklevel=3,
    )


def read_depth_png(path: Path, per_metre: float = 1000.0, *, error=None) -> np.ndarray:
    """A single-channel 16-bit depth PNG → (H, W) float32 m at `per_metre` units per metre (0 stays 0: missing);
    `error` (default PanoramaFileError) is raised, naming the file, for an undecodable or wrong-typed one."""
    error = PanoramaFileError if error is None else error
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise error(f"cannot decode depth PNG {path} (unreadable or corrupt)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        units = "millimetres" if per_metre == 1000.0 else f"{per_metre:g} per metre"
        raise error(f"depth PNG {path} must be single-channel 16-bit {units}, got {raw.dtype} with shape {raw.shape}")
    return (raw.astype(np.float64) / per_metre).astype(np.float32)


def read_depth(path: str | os.PathLike, *, allow_inf: bool = False) -> np.ndarray:
    """A depth file → (H, W) float32 m: EXR (m), 16-bit PNG (millimetres, 0 = missing) or .npy (m).

    Raises FileNotFoundError or ValueError (naming the file) when it is missing, corrupt, not 2-D, NaN,
    negative or (unless allow_inf) inf.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth file not found: {path}")
    ext = path.suffix.lower()
    if ext == ".exr":
        depth = _read_exr(path)
    elif ext == ".png":
        depth = read_depth_png(path)
    elif ext == ".npy":
        try:
            depth = load_npy(path)
        except Exception as err:
            raise PanoramaFileError(f"cannot read depth array {path}: {err}") from None
        if not np.issubdtype(depth.dtype, np.number):
            raise PanoramaFileError(f"depth array {path} is not numeric (dtype {depth.dtype})")
        depth = depth.astype(np.float32)
    else:
        raise PanoramaFileError(f"unsupported depth file type {path} (use .exr, .png or .npy)")
    if depth.ndim != 2:
        raise PanoramaFileError(f"depth {path} must be 2-D (H, W), got shape {depth.shape}")
    if np.isnan(depth).any():
        raise PanoramaFileError(f"depth {path} contains {int(np.isnan(depth).sum())} NaN values")
    if not allow_inf and np.isinf(depth).any():
        raise PanoramaFileError(
            f"depth {path} contains {int(np.isinf(depth).sum())} inf values (allow_inf=True treats them as far)"
        )
    if (depth < 0).any():
        raise PanoramaFileError(f"depth {path} has negative values (min {float(depth.min()):.4g})")
    return depth


def _find_pairs(root: Path, layout: str) -> tuple[str, dict[str, tuple[Path, Path | None]]]:
    """(layout, {name: (rgb path, depth path or None when missing)})."""
    if layout == "auto":
        if (root / "rgb").is_dir() and (root / "depth").is_dir():
            layout = "plain"
        elif any("emission" in p.name for p in root.rglob("*.png")):
            layout = "published"
        else:
            raise FileNotFoundError(
                f"{root} holds neither the plain layout (rgb/ and depth/ folders) nor the published one "
                "(*emission*.png with *depth*.exr beside it)"
            )
    pairs: dict[str, tuple[Path, Path | None]] = {}
    if layout == "plain":
        rgb_dir, depth_dir = root / "rgb", root / "depth"
        for d in (rgb_dir, depth_dir):
            if not d.is_dir():
                raise FileNotFoundError(f"plain layout needs the folder {d}")
        depth_files: dict[str, list[Path]] = {}
        for p in sorted(depth_dir.iterdir()):
            if p.suffix.lower() in _DEPTH_EXTS:
                depth_files.setdefault(p.stem, []).append(p)
        for p in sorted(rgb_dir.iterdir()):
            if p.suffix.lower() not in _RGB_EXTS:
                continue
            if p.stem in pairs:
                raise PanoramaFileError(f"two RGB files for panorama {p.stem!r} in {rgb_dir}")
            found = depth_files.get(p.stem, [])
            if len(found) > 1:
                raise PanoramaFileError(f"several depth files for {p.name}: {[f.name for f in found]}")
            pairs[p.stem] = (p, found[0] if found else None)
        orphans = sorted(set(depth_files) - set(pairs))
        for name in orphans:
            pairs[name] = (None, depth_files[name][0])
    elif layout == "published":
        for p in sorted(root.rglob("*.png")):
            if "emission" not in p.name:
                continue
            depth = p.with_name(p.name.replace("emission", "depth")).with_suffix(".exr")
            name = p.relative_to(root).with_suffix("").as_posix()
            pairs[name] = (p, depth if depth.is_file() else None)
    else:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if not pairs:
        raise FileNotFoundError(f"no panoramas found in {root} ({layout} layout)")
    return layout, pairs


class SkipOrRaise:
    """A source's handling of a bad file: raise it (on_error "raise") or record it in `skipped` ("skip")."""

    on_error: str
    skipped: dict[str, str]

    def _problem(self, name: str, message: str, kind: type[Exception]) -> None:
        if self.on_error == "raise":
            raise kind(message)
        self.skipped[name] = message


def save_checks(record: Path, checked: dict, passed: dict) -> None:
    """Write the record of the files that passed their checks (atomically), when it changed."""
    if checked != passed:
        record.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(record) as tmp:
            tmp.write_text(json.dumps(checked))


class FolderSource(SkipOrRaise):
    """Panoramas from a folder (see the module doc for layouts, checks and the manifest).

    on_error "raise" (default) or "skip"; validate decodes every pair once when opening (sizes, NaN/inf), so
    that bad files are found before training; manifest: the split file (default: <cache>/folders/<hash of the
    root>.json).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        layout: str = "auto",
        split_seed: int = 0,
        test_fraction: float = 0.15,
        on_error: str = "raise",
        validate: bool = True,
        allow_inf: bool = False,
        manifest: str | os.PathLike | None = None,
        cache: str | os.PathLike | None = None,
        progress: bool = True,
    ):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.root = Path(root).expanduser().resolve()
        if not self.root.is_dir():
            raise FileNotFoundError(f"panorama folder not found: {self.root}")
        self.on_error, self.allow_inf = on_error, allow_inf
        self.layout, pairs = _find_pairs(self.root, layout)
        self.skipped: dict[str, str] = {}
        good: dict[str, tuple[Path, Path]] = {}
        for name, (rgb, depth) in pairs.items():
            if rgb is None or depth is None:
                have, miss = (depth, "RGB") if rgb is None else (rgb, "depth")
                self._problem(name, f"panorama {name}: {have} has no {miss} partner", FileNotFoundError)
                continue
            good[name] = (rgb, depth)
        if validate:
            self._validate(good, cache, progress)
        if self.skipped:
            warn_skipped(self.skipped, f"of {len(pairs)} panoramas in {self.root}")
        self.names = sorted(good)
        self._files = [good[n] for n in self.names]
        self.splits = self._load_or_write_manifest(manifest, cache, split_seed, test_fraction)
        # The key names the content (test-set caches depend on it): file sizes and modification times make an
        # edited or replaced file a new key, so a cached test set is never stale.
        stamps = [[f.stat().st_size, f.stat().st_mtime_ns] for pair in self._files for f in pair]
        blob = json.dumps(
            {"root": str(self.root), "names": self.names, "splits": self.splits, "files": stamps},
            sort_keys=True,
        )
        self.key = f"folder-{self.root.name}-{hashlib.sha1(blob.encode()).hexdigest()[:16]}"

    def _validate(self, good: dict[str, tuple[Path, Path]], cache, progress: bool) -> None:
        """Decode every pair once (removing the bad ones from `good`); pairs that passed before with the same
        file sizes and modification times are remembered in the cache and not decoded again."""
        from darswin_jax._progress import Progress

        digest = hashlib.sha1(str(self.root).encode()).hexdigest()[:16]
        record = cache_dir(cache) / "folders" / f"{self.root.name}-{digest}-checked.json"
        try:
            passed = json.loads(record.read_text()) if record.exists() else {}
        except ValueError:
            passed = {}  # an unreadable record only costs a re-check
        checked: dict[str, list[int]] = {}
        bar = Progress(len(good), desc=f"checking {self.root.name}", unit="pano", disable=not progress)
        for name in list(good):
            stamp = [v for f in good[name] for v in (f.stat().st_size, f.stat().st_mtime_ns)]
            if passed.get(name) == stamp:  # passed the strict check (no inf) before: passes any check
                checked[name] = stamp
            else:
                try:
                    self._read(*good[name])
                    if not self.allow_inf:  # remember strict passes only
                        checked[name] = stamp
                except (ValueError, FileNotFoundError) as err:
                    self._problem(name, str(err), type(err))
                    del good[name]
            bar.update(1)
        bar.close()
        save_checks(record, checked, passed)

    def _read(self, rgb_path: Path, depth_path: Path) -> tuple[np.ndarray, np.ndarray]:
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, allow_inf=self.allow_inf)
        if rgb.shape[:2] != depth.shape:
            raise PanoramaFileError(
                f"size mismatch: {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}, {depth_path} is "
                f"{depth.shape[1]}x{depth.shape[0]}"
            )
        h, w = depth.shape
        if w != 2 * h:
            raise PanoramaFileError(f"{rgb_path} is {w}x{h}, not an equirectangular 2:1 panorama")
        return rgb, depth

    def _load_or_write_manifest(self, manifest, cache, seed: int, test_fraction: float) -> dict[str, list[str]]:
        if manifest is None:
            digest = hashlib.sha1(str(self.root).encode()).hexdigest()[:16]
            manifest = cache_dir(cache) / "folders" / f"{self.root.name}-{digest}-seed{seed}.json"
        self.manifest = Path(manifest)
        if self.manifest.exists():
            try:
                saved = json.loads(self.manifest.read_text())
                splits = {"train": list(saved["train"]), "test": list(saved["test"])}
            except (ValueError, KeyError, TypeError) as err:
                raise ValueError(f"manifest {self.manifest} is not a split file: {err}") from None
            known = set(splits["train"]) | set(splits["test"])
            present = set(self.names)
            missing = sorted(known - present - set(self.skipped))
            if missing:
                raise FileNotFoundError(
                    f"manifest {self.manifest} lists {len(missing)} panoramas that are not in {self.root}, "
                    "e.g. "
                    f"{missing[0]!r}"
                )
            new = sorted(present - known)
            if new:
                warnings.warn(
                    f"{len(new)} panoramas of {self.root} are not in the manifest {self.manifest}: left out "
                    f"(delete the manifest to re-split), e.g. {new[0]!r}",
                    stacklevel=3,
                )
            return {k: [n for n in v if n in present] for k, v in splits.items()}
        splits = split_names(self.names, seed=seed, test_fraction=test_fraction)
        self.manifest.parent.mkdir(parents=True, exist_ok=True)
        record = {
            "root": str(self.root),
            "layout": self.layout,
            "split_seed": seed,
            "test_fraction": test_fraction,
            "skipped": self.skipped,
            **splits,
        }
        with atomic_path(self.manifest) as tmp:
            tmp.write_text(json.dumps(record, indent=1))
        return splits

    def __len__(self) -> int:
        return len(self.names)

    def split_indices(self, split: str) -> np.ndarray:
        """Indices of the panoramas of `split` ("train", "test" or "all"), ascending."""
        return indices_of_split(self.names, self.splits, split)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Panorama `index`: RGB (H, W, 3) uint8 and depth (H, W) float32 metres; errors name the file."""
        if not 0 <= index < len(self.names):
            raise IndexError(f"panorama index {index} out of range [0, {len(self.names)})")
        return self._read(*self._files[index])
