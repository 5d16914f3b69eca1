"""Fixed-lens test sets: the test panoramas at ξ = 0, 0.05, ..., 1.0 (or through any `lens.RadialLens`), yaw 0,
rendered once and cached as npz."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from darswin_jax import lens, lens_text
from darswin_jax._atomic import atomic_path
from darswin_jax.data.bands import TEST_XIS
from darswin_jax.data.common import MAX_DEPTH, cache_dir, normalize_rgb
from darswin_jax.data.fisheye import fisheye_from_panorama

__all__ = ["lens_key", "test_set", "test_sets", "TEST_XIS"]

_TESTSET_VERSION = 1


def lens_key(curve) -> float | lens.RadialLens:
    """ξ as a float for a number or one concrete `UnifiedLens` (so it keys and renders as the ξ sets always have);
    any other lens as one concrete lens (`lens.host_lens`)."""
    if not isinstance(curve, lens.RadialLens):
        return float(curve)
    one = lens.host_lens(curve)
    return float(one.xi) if isinstance(one, lens.UnifiedLens) else one


def _cache_path(source, curve: float | lens.RadialLens, settings: dict, cache) -> Path | None:
    key = getattr(source, "key", None)
    if key is None:
        return None
    if isinstance(curve, lens.RadialLens):
        spec = lens_text.lens_spec(curve)
        blob = json.dumps({"source": key, "lens": spec, "v": _TESTSET_VERSION, **settings}, sort_keys=True)
        digest = hashlib.sha1(blob.encode()).hexdigest()[:16]
        return cache_dir(cache) / "testsets" / f"lens_{spec.partition(':')[0]}_{digest}.npz"
    blob = json.dumps({"source": key, "xi": round(float(curve), 6), "v": _TESTSET_VERSION, **settings}, sort_keys=True)
    digest = hashlib.sha1(blob.encode()).hexdigest()[:16]
    return cache_dir(cache) / "testsets" / f"xi{float(curve):.3f}_{digest}.npz"


def test_set(
    source,
    xi: float | lens.RadialLens,
    *,
    split: str = "test",
    size: int = 64,
    render_size: int = 512,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    max_depth: float = MAX_DEPTH,
    cache: str | os.PathLike | None = None,
    use_cache: bool = True,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """The split's panoramas as fisheyes at fixed ξ, yaw 0, no augmentation: a dict of stacked arrays with the
    batch keys (image (N, S, S, 3) normalised, depth (N, S, S) metres, mask (N, S, S) bool, xi (N,) float32)
    plus index (N,) int64, the panorama indices. Cached on disk (npz) by source key, ξ and settings.

    xi may be any one `lens.RadialLens`: a `UnifiedLens` is its ξ set (the same file and arrays); another lens's set
    has, instead of xi, its parameters as `lens_<field>` (N,) float32 arrays (none for a lens without parameters),
    keyed in the cache by `lens_text.lens_spec`."""
    from darswin_jax._progress import Progress
    from darswin_jax.lens import check_lens

    xi = lens_key(xi)
    if isinstance(xi, lens.RadialLens):
        xi.check(float(fov_deg))
    else:
        check_lens(xi, float(fov_deg))
    settings = dict(
        split=split,
        size=int(size),
        render_size=int(render_size),
        fov_deg=float(fov_deg),
        max_depth=float(max_depth),
    )
    path = _cache_path(source, xi, settings, cache) if use_cache else None
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    indices = source.split_indices(split)
    if len(indices) == 0:
        raise ValueError(f"split {split!r} of the source is empty")
    is_lens = isinstance(xi, lens.RadialLens)
    xi32 = xi if is_lens else float(np.float32(xi))
    desc = f"test set {lens_text.lens_spec(xi)}" if is_lens else f"test set xi={xi:.2f}"
    rgbs, depths, masks = [], [], []
    bar = Progress(len(indices), desc=desc, unit="img", disable=not progress)
    for i in indices:
        rgb, depth = source.load(int(i))
        f_rgb, f_depth, f_mask = fisheye_from_panorama(
            rgb, depth, xi32, size=size, render_size=render_size, fov_deg=fov_deg, max_depth=max_depth
        )
        rgbs.append(f_rgb)
        depths.append(f_depth)
        masks.append(f_mask)
        bar.update(1)
    bar.close()
    out = {
        "image": normalize_rgb(np.stack(rgbs)),
        "depth": np.stack(depths).astype(np.float32),
        "mask": np.stack(masks),
    }
    if is_lens:
        for name, value in (xi.params() or {}).items():
            out[f"lens_{name}"] = np.full(len(indices), value, dtype=np.float32)
    else:
        out["xi"] = np.full(len(indices), xi32, dtype=np.float32)
    out["index"] = np.asarray(indices, dtype=np.int64)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            np.savez(tmp, **out)
    return out


def test_sets(source, xis=TEST_XIS, *, progress: bool = True, **options) -> dict[float, dict[str, np.ndarray]]:
    """All fixed-ξ test sets (default the 21 ξ = 0, 0.05, ..., 1.0) → {ξ: test_set(...)}, with progress."""
    from darswin_jax._progress import Progress

    bar = Progress(len(xis), desc="test sets", unit="set", disable=not progress)
    out = {}
    start = time.perf_counter()
    for xi in xis:
        out[float(xi)] = test_set(source, xi, **options)
        bar.update(1, xi=float(xi))
    bar.close()
    test_sets.last_seconds = time.perf_counter() - start
    return out
