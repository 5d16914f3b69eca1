"""Procedural indoor scenes, the built-in data: seed → equirectangular RGB + exact metric depth.

`ProceduralSource(style=...)` caches the panoramas of one scene style: "classic" (the default: the generator below),
"random" (the randomised rooms of `scenes.py`) or "heldout" (a randomised style that training never uses).

A classic scene is a box room around the camera (floor, ceiling, four walls) with furniture-like boxes (some rotated
about the vertical), tables (a top on four legs), pillars (vertical cylinders) and spheres, each with a
procedural solid texture of known metric scale (checkers, planks, stripes, smooth noise) and Lambertian
shading from a point light. Rays are cast from the camera at the origin, vectorised over all pixels (one numpy
pass per primitive); the depth is the exact ray distance to the first hit, in metres (rooms reach beyond 8 m,
which the fisheye mask calls invalid).

Geometry uses the panorama convention of `fisheye.py`: y up, −z forward, x right.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from darswin_jax import lens
from darswin_jax._atomic import atomic_path
from darswin_jax.data.common import cache_dir as _cache_dir
from darswin_jax.data.common import load_npy
from darswin_jax.data.fisheye import fisheye_rays, panorama_rays
from darswin_jax.data.split import indices_of_split, split_names

__all__ = [
    "GENERATOR_VERSION",
    "PANORAMAS",
    "SCENE_STYLES",
    "TRAIN_STYLES",
    "DEFAULT_STYLE",
    "Box",
    "Material",
    "Pillar",
    "Scene",
    "Sphere",
    "scene_from_seed",
    "render_rays",
    "render_panorama",
    "render_fisheye",
    "ProceduralSource",
]

# Bump when a generator's output changes, so that old caches are not reused.
GENERATOR_VERSION = 1  # the classic scenes
RANDOM_VERSION = 1  # the randomised styles (scenes.py)
SCENE_STYLES = ("random", "heldout", "classic", "random-point", "random-level", "heldout-level")
# The held-out styles are for evaluation only; random-point and random-level are one-factor variants of random,
# heldout-level the held-out scenes through a level camera.
TRAIN_STYLES = ("random", "classic", "random-point", "random-level")
# The default stays classic: the default model trained on "random" scored lower on every style (docs/results/scenes).
DEFAULT_STYLE = "classic"
# The built-in scene set's size: 255 training and 45 test panoramas after the 85/15 split.
PANORAMAS = 300


@dataclasses.dataclass(frozen=True)
class Material:
    """A solid texture: `kind` 0 plain, 1 checker, 2 planks, 3 stripes, 4 smooth noise; `scale` in metres."""

    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    kind: int = 0
    scale: float = 0.5
    axis: int = 0  # stripe / plank direction (0 x, 1 y, 2 z)
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float  # rotation about +y, rad
    material: Material


@dataclasses.dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    material: Material


@dataclasses.dataclass(frozen=True)
class Pillar:
    """A vertical cylinder from floor to ceiling."""

    center_xz: tuple[float, float]
    radius: float
    material: Material


@dataclasses.dataclass(frozen=True)
class Scene:
    """A room [lo, hi] (camera at the origin, strictly inside) and its contents; materials per room face."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    faces: tuple[Material, ...]  # 6 materials: -x, +x, -y (floor), +y (ceiling), -z, +z
    boxes: tuple[Box, ...] = ()
    spheres: tuple[Sphere, ...] = ()
    pillars: tuple[Pillar, ...] = ()
    light: tuple[float, float, float] = (0.0, 1.0, 0.0)
    ambient: float = 0.35


def _random_color(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.95) -> tuple[float, float, float]:
    base = rng.uniform(lo, hi)
    tint = rng.uniform(-0.25, 0.25, size=3)
    return tuple(float(c) for c in np.clip(base + tint, 0.03, 1.0))


def _random_material(rng: np.random.Generator, *, kinds=(0, 1, 2, 3, 4)) -> Material:
    c1 = _random_color(rng)
    c2 = tuple(float(np.clip(c * rng.uniform(0.45, 0.85), 0.02, 1.0)) for c in c1)
    return Material(
        color=c1,
        color2=c2,
        kind=int(rng.choice(kinds)),
        scale=float(rng.uniform(0.15, 0.8)),
        axis=int(rng.integers(0, 3)),
        phase=tuple(float(p) for p in rng.uniform(0, 2 * np.pi, size=3)),
    )


def scene_from_seed(seed: int | tuple[int, ...]) -> Scene:
    """A random indoor scene, deterministic for `seed` (an int or a tuple of ints, as numpy seeds take)."""
    rng = np.random.default_rng(seed)
    # Room size (m) and camera position inside it: rooms from a small bedroom to a large hall.
    size = np.array([rng.uniform(2.5, 12.0), rng.uniform(2.3, 3.8), rng.uniform(2.5, 12.0)])
    cam = np.array([rng.uniform(0.2, 0.8) * size[0], rng.uniform(0.9, 1.8), rng.uniform(0.2, 0.8) * size[2]])
    cam[1] = min(cam[1], size[1] - 0.4)
    lo = -cam
    hi = size - cam
    floor_y, ceil_y = lo[1], hi[1]
    wall = _random_material(rng, kinds=(0, 0, 3, 4))
    faces = (
        wall if rng.random() < 0.6 else _random_material(rng, kinds=(0, 3, 4)),
        wall,
        _random_material(rng, kinds=(1, 2, 2, 4)),  # floor: tiles, planks or carpet
        _random_material(rng, kinds=(0, 0, 4)),  # ceiling
        wall,
        wall if rng.random() < 0.6 else _random_material(rng, kinds=(0, 3, 4)),
    )

    def free_spot(half_x: float, half_z: float, margin: float = 0.35) -> tuple[float, float] | None:
        # A floor position inside the room whose footprint keeps `margin` from the camera.
        if lo[0] + half_x >= hi[0] - half_x or lo[2] + half_z >= hi[2] - half_z:
            return None  # does not fit in this room
        for _ in range(20):
            x = rng.uniform(lo[0] + half_x, hi[0] - half_x)
            z = rng.uniform(lo[2] + half_z, hi[2] - half_z)
            if abs(x) > half_x + margin or abs(z) > half_z + margin:
                return float(x), float(z)
        return None

    boxes: list[Box] = []
    for _ in range(int(rng.integers(3, 9))):  # cabinets, sofas, beds, crates
        hx, hz = rng.uniform(0.2, 1.2, size=2)
        hy = rng.uniform(0.2, 1.1)
        if rng.random() < 0.35:  # against a wall, aligned with it
            spot = free_spot(hx, hz)
            if spot is None:
                continue
            x, z = spot
            side = int(rng.integers(0, 4))
            x = [lo[0] + hx, hi[0] - hx, x, x][side]
            z = [z, z, lo[2] + hz, hi[2] - hz][side]
            if abs(x) <= hx + 0.35 and abs(z) <= hz + 0.35:
                continue
            yaw = 0.0
        else:
            r = float(np.hypot(hx, hz))
            spot = free_spot(r, r)
            if spot is None:
                continue
            x, z = spot
            yaw = float(rng.uniform(0, np.pi / 2))
        boxes.append(Box((x, floor_y + hy, z), (float(hx), float(hy), float(hz)), yaw, _random_material(rng)))
    for _ in range(int(rng.integers(0, 3))):  # tables: a top slab on four legs
        hx, hz = rng.uniform(0.3, 0.9, size=2)
        height = rng.uniform(0.45, 1.0)
        r = float(np.hypot(hx, hz))
        spot = free_spot(r, r)
        if spot is None or height > cam[1] - 0.15 and abs(spot[0]) < r + 0.35 and abs(spot[1]) < r + 0.35:
            continue
        x, z = spot
        yaw = float(rng.uniform(0, np.pi / 2))
        mat = _random_material(rng, kinds=(0, 2, 4))
        boxes.append(Box((x, floor_y + height - 0.025, z), (float(hx), 0.025, float(hz)), yaw, mat))
        leg = 0.03
        c, s = np.cos(yaw), np.sin(yaw)
        for sx in (-1, 1):
            for sz in (-1, 1):
                lx, lz = sx * (hx - 0.06), sz * (hz - 0.06)
                # local (lx, lz) rotated by the table's yaw (same convention as Box.yaw below)
                wx, wz = x + c * lx + s * lz, z - s * lx + c * lz
                boxes.append(Box((wx, floor_y + (height - 0.05) / 2, wz), (leg, (height - 0.05) / 2, leg), yaw, mat))
    spheres: list[Sphere] = []
    for _ in range(int(rng.integers(0, 4))):
        rad = rng.uniform(0.15, 0.6)
        spot = free_spot(rad, rad, margin=0.3)
        if spot is None:
            continue
        y = floor_y + rad if rng.random() < 0.6 else rng.uniform(floor_y + rad, ceil_y - rad)
        if np.sqrt(spot[0] ** 2 + y**2 + spot[1] ** 2) < rad + 0.3:
            continue
        spheres.append(Sphere((spot[0], float(y), spot[1]), float(rad), _random_material(rng)))
    pillars: list[Pillar] = []
    for _ in range(int(rng.integers(0, 3))):
        rad = rng.uniform(0.1, 0.35)
        spot = free_spot(rad, rad, margin=0.4)
        if spot is not None:
            pillars.append(Pillar(spot, float(rad), _random_material(rng, kinds=(0, 3, 4))))
    light = (
        float(rng.uniform(lo[0] + 0.3, hi[0] - 0.3)),
        float(ceil_y - 0.15),
        float(rng.uniform(lo[2] + 0.3, hi[2] - 0.3)),
    )
    return Scene(
        lo=tuple(float(v) for v in lo),
        hi=tuple(float(v) for v in hi),
        faces=faces,
        boxes=tuple(boxes),
        spheres=tuple(spheres),
        pillars=tuple(pillars),
        light=light,
        ambient=float(rng.uniform(0.25, 0.45)),
    )


def _shade_texture(material: Material, p: np.ndarray) -> np.ndarray:
    """Albedo (N, 3) of a solid texture at points p (N, 3), metres."""
    c1 = np.asarray(material.color, dtype=np.float32)
    c2 = np.asarray(material.color2, dtype=np.float32)
    s = material.scale
    if material.kind == 0:
        t = np.zeros(len(p), dtype=np.float32)
    elif material.kind == 1:  # checker tiles
        t = (np.floor(p[:, 0] / s) + np.floor(p[:, 1] / s) + np.floor(p[:, 2] / s)) % 2
    elif material.kind == 2:  # planks: stripes along one horizontal axis, offset per row, with grain
        a = 0 if material.axis != 2 else 2
        b = 2 - a
        row = np.floor(p[:, b] / (0.4 * s))
        grain = 0.5 + 0.5 * np.sin(p[:, a] * 9.0 / s + row * 2.7 + material.phase[0])
        seam = ((p[:, a] / (2.0 * s) + 0.37 * row) % 1.0) < 0.04
        t = 0.35 * grain + 0.65 * (row % 2) * 0.5 + seam
    elif material.kind == 3:  # stripes
        t = (np.sin(p[:, material.axis] * np.pi / s + material.phase[0]) > 0).astype(np.float32)
    else:  # smooth noise: a few oriented sinusoids
        t = np.zeros(len(p), dtype=np.float32)
        for k, ph in enumerate(material.phase):
            w = np.array([np.cos(ph * 3 + k), 0.7 * np.sin(ph + k), np.sin(ph * 3 + k)]) / s
            t = t + np.sin(p @ w.astype(np.float32) + ph)
        t = 0.5 + t / 6.0
    t = np.clip(t, 0.0, 1.0).astype(np.float32)[:, None]
    return c1 * (1 - t) + c2 * t


def render_rays(scene, rays: np.ndarray, *, chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast unit rays (..., 3) from the origin: RGB (..., 3) float32 in [0, 1], depth (...) float32 m.

    `scene` is a classic `Scene` or a randomised `scenes.RandomScene` (rays in its camera's frame)."""
    from darswin_jax.data.scenes import RandomScene, render_random_rays

    if isinstance(scene, RandomScene):
        return render_random_rays(scene, rays, chunk=chunk)
    rays = np.asarray(rays, dtype=np.float64)
    shape = rays.shape[:-1]
    flat = rays.reshape(-1, 3)
    rgb = np.empty((len(flat), 3), dtype=np.float32)
    depth = np.empty(len(flat), dtype=np.float32)
    for s in range(0, len(flat), chunk):  # chunks bound the temporaries; each chunk is one vectorised pass
        rgb[s : s + chunk], depth[s : s + chunk] = _render_chunk(scene, flat[s : s + chunk])
    return rgb.reshape(shape + (3,)), depth.reshape(shape)


def _box_frame(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """(rotation R with world = R · local, origin in the box frame) for a box seen from the world origin."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    # rotation about +y by the yaw: x = c·lx + s·lz, z = −s·lx + c·lz
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return rot, rot.T @ (-np.asarray(box.center))


def _box_hit(box: Box, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: entry distance (inf on a miss) and the entry axis, for rays d (n, 3) from the origin."""
    rot, o_l = _box_frame(box)
    d_l = d @ rot  # rows: Rᵀ d
    h = np.asarray(box.half)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_l
        t1 = (-h - o_l) * inv
        t2 = (h - o_l) * inv
    tn = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf)
    tf = np.nan_to_num(np.maximum(t1, t2), nan=np.inf)
    ax = tn.argmax(axis=1)
    t_near = np.take_along_axis(tn, ax[:, None], axis=1)[:, 0]
    t_far = tf.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf), ax


def _sphere_hit(center: np.ndarray, radius: float, d: np.ndarray) -> np.ndarray:
    """Nearest positive distance to a sphere (inf on a miss), rays d (n, 3) from the origin."""
    b = d @ center
    disc = b * b - (center @ center - radius * radius)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _pillar_hit(pil: Pillar, d: np.ndarray) -> np.ndarray:
    cx, cz = pil.center_xz
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = d[:, 0] * cx + d[:, 2] * cz
    disc = b * b - a * (cx * cx + cz * cz - pil.radius**2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc >= 0) & (a > 0) & (t > 0), t, np.inf)


def _render_chunk(scene: Scene, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(d)
    rows = np.arange(n)
    lo, hi = np.asarray(scene.lo), np.asarray(scene.hi)
    # Pass 1, distances only. Room: the exit distance from the box that contains the origin.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(d > 0, hi / d, np.where(d < 0, lo / d, np.inf))
    axis = np.argmin(t_axis, axis=1)
    t_best = t_axis[rows, axis]
    obj = 2 * axis + (d[rows, axis] > 0)  # 0 -x, 1 +x, 2 floor, 3 ceiling, 4 -z, 5 +z; objects are 6, 7, ...
    prims = [("box", b) for b in scene.boxes] + [("sphere", s) for s in scene.spheres]
    prims += [("pillar", p) for p in scene.pillars]
    box_axis = {}
    for k, (kind, prim) in enumerate(prims, start=6):
        if kind == "pillar":
            idx = rows
            t = _pillar_hit(prim, d)
        else:
            # Cull with the bounding sphere first: most objects cover a small part of the panorama.
            center = np.asarray(prim.center)
            radius = float(np.linalg.norm(prim.half)) if kind == "box" else prim.radius
            idx = np.nonzero(np.isfinite(_sphere_hit(center, radius, d)) | (center @ center <= radius * radius))[0]
            if kind == "box":
                t, ax = _box_hit(prim, d[idx])
                box_axis[k] = (idx, ax)
            else:
                t = _sphere_hit(center, prim.radius, d[idx])
        closer = t < t_best[idx]
        t_best[idx[closer]] = t[closer]
        obj[idx[closer]] = k
    # Pass 2, per surface: normal and texture coordinates of the rays it won.
    p_world = t_best[:, None] * d
    normal = np.zeros((n, 3))
    room = obj < 6
    normal[rows[room], axis[room]] = -np.sign(d[rows[room], axis[room]])
    albedo = np.empty((n, 3), dtype=np.float32)
    for k in np.unique(obj):
        sel = np.nonzero(obj == k)[0]
        if k < 6:
            albedo[sel] = _shade_texture(scene.faces[k], p_world[sel].astype(np.float32))
            continue
        kind, prim = prims[k - 6]
        if kind == "box":
            rot, o_l = _box_frame(prim)
            idx, ax = box_axis[k]
            ax_sel = ax[np.searchsorted(idx, sel)]
            d_l = d[sel] @ rot
            n_l = np.zeros((len(sel), 3))
            n_l[np.arange(len(sel)), ax_sel] = -np.sign(d_l[np.arange(len(sel)), ax_sel])
            normal[sel] = n_l @ rot.T
            tex = o_l + t_best[sel, None] * d_l
        elif kind == "sphere":
            tex = p_world[sel] - np.asarray(prim.center)
            normal[sel] = tex / prim.radius
        else:
            cx, cz = prim.center_xz
            tex = p_world[sel]
            normal[sel] = np.stack([tex[:, 0] - cx, np.zeros(len(sel)), tex[:, 2] - cz], axis=1) / prim.radius
        albedo[sel] = _shade_texture(prim.material, tex.astype(np.float32))
    to_light = np.asarray(scene.light) - p_world
    dist_l = np.linalg.norm(to_light, axis=1)
    lambert = np.clip(np.sum(normal * to_light, axis=1) / np.maximum(dist_l, 1e-6), 0.0, 1.0)
    # Point light with a soft inverse-square fall-off, plus ambient; a gentle gamma keeps dark rooms visible.
    light = scene.ambient + (1.0 - scene.ambient) * lambert / (1.0 + (dist_l / 4.0) ** 2) * 1.6
    rgb = np.clip(albedo * light[:, None].astype(np.float32), 0.0, 1.0) ** (1 / 1.2)
    return rgb.astype(np.float32), t_best.astype(np.float32)


def render_panorama(scene: Scene, height: int = 512, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The scene's equirectangular panorama (W = 2H): RGB (H, W, 3) uint8 and depth (H, W) float32 m."""
    width = 2 * height if width is None else width
    if height < 2 or width != 2 * height:
        raise ValueError(f"panorama size must be H x 2H with H >= 2, got {height} x {width}")
    rgb, depth = render_rays(scene, panorama_rays(height, width))
    return np.round(rgb * 255).astype(np.uint8), depth


def render_fisheye(
    scene: Scene, xi: float, *, fov_deg: float = lens.DEFAULT_FOV_DEG, size: int = 64, yaw_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the scene directly through the unified lens: RGB (S, S, 3) float32, depth (S, S), inside mask.

    The independent check of `fisheye_from_panorama`: no panorama and no interpolation involved.
    """
    rays, inside = fisheye_rays(xi, fov_deg=fov_deg, size=size, yaw_deg=yaw_deg)
    rgb, depth = render_rays(scene, rays)
    rgb[~inside] = 0
    depth[~inside] = 0
    return rgb, depth, inside


def scene_of(style: str, seed: int | tuple[int, ...]):
    """The scene of `style` (one of SCENE_STYLES) for `seed`."""
    if style == "classic":
        return scene_from_seed(seed)
    from darswin_jax.data.scenes import random_scene

    return random_scene(seed, style)


def _render_to(style: str, seed: tuple[int, int], height: int, paths: tuple[Path, Path, Path | None]) -> None:
    """Render one panorama and write its files atomically (concurrent generators never see half-written ones)."""
    scene = scene_of(style, seed)
    rgb, depth = render_panorama(scene, height, 2 * height)
    rgb_path, depth_path, meta_path = paths
    if meta_path is not None:
        with atomic_path(meta_path) as tmp:
            Path(tmp).write_text(json.dumps(scene.factors, indent=1, sort_keys=True))
    for path, array in ((depth_path, depth), (rgb_path, rgb)):
        with atomic_path(path) as tmp:
            np.save(tmp, array)


def _worker_main() -> None:
    """A generation worker (`_render_in_workers`): render the panoramas named by the JSON job on stdin, printing each
    index when its files are written; exit when the parent process is gone, so no worker outlives it."""
    import sys
    import threading

    job = json.loads(sys.stdin.readline())
    parent = job["parent"]

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()
    for i, paths in job["items"]:
        _render_to(job["style"], (job["seed"], i), job["height"], tuple(None if p is None else Path(p) for p in paths))
        print(i, flush=True)


def _render_in_workers(source: ProceduralSource, missing: list[int], workers: int, bar) -> None:
    """Render `missing` in `workers` fresh interpreters (subprocesses, not multiprocessing: a spawned child would
    re-run the caller's unguarded script, and a fork would copy JAX's threads mid-state)."""
    import subprocess
    import sys
    import threading

    procs = []
    for k in range(workers):
        items = [(i, [None if p is None else str(p) for p in source._paths(i)]) for i in missing[k::workers]]
        job = {
            "parent": os.getpid(),
            "style": source.style,
            "seed": source.seed,
            "height": source.height,
            "items": items,
        }
        proc = subprocess.Popen(
            [sys.executable, "-c", "from darswin_jax.data.procedural import _worker_main; _worker_main()"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        proc.stdin.write(json.dumps(job) + "\n")
        proc.stdin.close()
        procs.append(proc)
    lock = threading.Lock()

    def follow(proc) -> None:
        for _ in proc.stdout:
            with lock:
                bar.update(1)

    threads = [threading.Thread(target=follow, args=(p,), daemon=True) for p in procs]
    for t in threads:
        t.start()
    try:
        for t in threads:
            t.join()
        failed = [p for p in procs if p.wait() != 0]
    finally:
        for p in procs:  # an interrupt of the parent stops every worker too
            if p.poll() is None:
                p.kill()
    if failed:
        raise RuntimeError(f"a panorama generation worker failed:\n{failed[0].stderr.read().strip()}")


class ProceduralSource:
    """`count` procedural panoramas (height x 2·height) of one scene `style`, generated once and cached on disk.

    style: "classic" (the default), "random" (randomised) or "heldout" (never trained on). Panorama i depends
    only on (style, seed, i, height), so a larger count reuses a smaller one's cache; `factors(i)` is what the scene
    drew (room, lighting, textures, camera: the randomised styles). The train/test split is the seeded 85/15 split of
    `split_names`. Generation uses up to `workers` worker processes (default: one per CPU core, at most 8).
    """

    def __init__(
        self,
        count: int = PANORAMAS,
        *,
        height: int = 512,
        seed: int = 0,
        style: str = DEFAULT_STYLE,
        cache: str | os.PathLike | None = None,
        split_seed: int = 0,
        test_fraction: float = 0.15,
        progress: bool = True,
        workers: int | None = None,
    ):
        if not isinstance(count, (int, np.integer)) or count < 2:
            raise ValueError(f"count must be an integer >= 2 (a train and a test panorama), got {count!r}")
        if not isinstance(height, (int, np.integer)) or height < 4:
            raise ValueError(f"height must be an integer >= 4, got {height!r}")
        if style not in SCENE_STYLES:
            raise ValueError(f"unknown scene style {style!r}: choose one of {', '.join(SCENE_STYLES)}")
        self.count, self.height, self.width, self.seed = int(count), int(height), 2 * int(height), int(seed)
        self.style = style
        size = f"{self.height}x{self.width}"
        if style == "classic":
            folder, self.key = f"v{GENERATOR_VERSION}_{size}_seed{seed}", f"procedural-v{GENERATOR_VERSION}-{size}"
        else:
            folder = f"{style}-v{RANDOM_VERSION}_{size}_seed{seed}"
            self.key = f"procedural-{style}-v{RANDOM_VERSION}-{size}"
        self.key += f"-seed{seed}-n{count}-split{split_seed}"
        self.directory = _cache_dir(cache) / "procedural" / folder
        self.names = [f"scene_{i:05d}" for i in range(self.count)]
        self.splits = split_names(self.names, seed=split_seed, test_fraction=test_fraction)
        self.generation_seconds: float | None = None
        self.workers = workers
        self.generate(progress=progress)

    def __len__(self) -> int:
        return self.count

    def _paths(self, index: int) -> tuple[Path, Path, Path | None]:
        meta = None if self.style == "classic" else self.directory / f"{index:05d}_scene.json"
        return self.directory / f"{index:05d}_rgb.npy", self.directory / f"{index:05d}_depth.npy", meta

    def scene(self, index: int):
        """The scene of panorama `index` (a `Scene`, or a `scenes.RandomScene` for the randomised styles)."""
        return scene_of(self.style, (self.seed, int(index)))

    def factors(self, index: int) -> dict:
        """What the scene of panorama `index` drew: room type and size, camera, lighting, textures, objects."""
        return dict(self.scene(index).factors) if self.style != "classic" else {"style": "classic"}

    def generate(self, *, progress: bool = True) -> float:
        """Render and cache every missing panorama; returns the seconds spent (0 when all were cached)."""
        from darswin_jax._progress import Progress

        missing = [i for i in range(self.count) if not all(p.exists() for p in self._paths(i) if p is not None)]
        if not missing:
            self.generation_seconds = 0.0
            return 0.0
        self.directory.mkdir(parents=True, exist_ok=True)
        bar = Progress(
            len(missing),
            desc=f"generating {self.style} panoramas {self.height}x{self.width}",
            unit="pano",
            disable=not progress,
        )
        start = time.perf_counter()
        workers = self.workers if self.workers is not None else min(os.cpu_count() or 1, 8)
        # Worker processes pay an interpreter start each: only for sets large enough to gain from them.
        if workers > 1 and len(missing) >= 4 * workers and self.height >= 128:
            _render_in_workers(self, missing, workers, bar)
        else:
            for i in missing:
                _render_to(self.style, (self.seed, i), self.height, self._paths(i))
                bar.update(1)
        bar.close()
        self.generation_seconds = time.perf_counter() - start
        return self.generation_seconds

    def split_indices(self, split: str) -> np.ndarray:
        """Indices of the panoramas of `split` ("train", "test" or "all"), ascending."""
        return indices_of_split(self.names, self.splits, split)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Panorama `index`: RGB (H, W, 3) uint8 and depth (H, W) float32 m (read-only memory maps)."""
        if not 0 <= index < self.count:
            raise IndexError(f"panorama index {index} out of range [0, {self.count})")
        rgb_path, depth_path, _ = self._paths(index)
        return load_npy(rgb_path, mmap_mode="r"), load_npy(depth_path, mmap_mode="r")
