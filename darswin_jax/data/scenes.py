"""Randomised indoor scenes (domain randomisation): seed + style → equirectangular RGB + exact metric depth.

A style (`STYLES`) names which values each factor may take; a scene draws every factor from its seed:
- the room: one box, a hall (high ceiling), an L-shape, a corridor, two rooms joined by a doorway, or (held out) an
  attic under a sloped ceiling; floor sides 1.5-15 m, ceilings 2.1-8 m. A room is a union of axis-aligned cells
  (and a ceiling plane), so a ray's exit is exact: the end of the run of overlapping cell intervals that holds 0;
- the contents: 0-24 furniture boxes (some against walls, some rotated), tables, spheres, pillars and small clutter
  (on the floor or on furniture), in varied sizes;
- textures: solid procedural ones of metric scale 0.05-2 m (plain, checkers, planks, stripes, noise, bricks, dots,
  gradients; held out: marble and cells) and natural photographs that scikit-image ships, tiled by mirroring and
  warped, recoloured (held out: a separate set of photographs);
- lighting: none (flat albedo), ambient, or 1-3 coloured point lights with optional cast shadows (held out: soft
  area lights); an exposure and a gamma;
- the camera: height 0.3-2.5 m (below the ceiling), pitch ±20°, roll ±12°, anywhere in the first cell.
Every factor is reported in `Scene.factors` (and, for the cached panoramas, in a JSON beside each one).

The depth is the exact distance along each panorama ray to the first surface, in metres. Geometry uses the
panorama convention of `fisheye.py` (y up, −z forward, x right); the panorama is in the camera's frame, so the
camera's pitch and roll tilt the room in the image.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "AREA_RANGE",
    "PHOTOS",
    "STYLES",
    "RandomScene",
    "Style",
    "Surface",
    "check_style",
    "random_scene",
    "render_random_rays",
]

# Floor areas of the randomised rooms (m²): for the pre-training's room-size classes.
AREA_RANGE = (1.5 * 2.0, 15.0 * 15.0)


@dataclasses.dataclass(frozen=True)
class Style:
    """The values each randomised factor may take (drawn uniformly among them unless said otherwise)."""

    name: str
    rooms: tuple[str, ...]  # room types: box, hall, l-shape, corridor, connected, attic
    textures: tuple[str, ...]  # procedural texture kinds
    photos: tuple[str, ...]  # scikit-image sample photographs used as textures
    lighting: tuple[str, ...]  # flat, ambient, point, area
    photo_fraction: float = 0.35  # share of surfaces textured with a photograph
    shadow_fraction: float = 0.5  # share of point-lit scenes whose first light casts shadows
    pitch_deg: float = 20.0  # camera pitch uniform in ±pitch_deg
    roll_deg: float = 12.0  # camera roll uniform in ±roll_deg


# Photographs that scikit-image ships inside its wheel (skimage/data), read with OpenCV.
PHOTOS = {
    "train": (
        "astronaut",
        "brick",
        "camera",
        "chelsea",
        "coffee",
        "coins",
        "moon",
        "motorcycle_left",
        "page",
        "rocket",
        "text",
        "color",
    ),
    "heldout": ("grass", "gravel", "ihc", "retina", "hubble_deep_field"),
}
_PHOTO_SUFFIX = {"retina": ".jpg", "rocket": ".jpg", "hubble_deep_field": ".jpg"}

STYLES: dict[str, Style] = {
    # The training style of the built-in data.
    "random": Style(
        name="random",
        rooms=("box", "box", "hall", "l-shape", "corridor", "connected"),
        textures=("plain", "checker", "planks", "stripes", "noise", "bricks", "dots", "gradient"),
        photos=PHOTOS["train"],
        lighting=("flat", "ambient", "point", "point", "point"),
    ),
    # Never used in training: other room type, texture kinds, photographs and lighting.
    "heldout": Style(
        name="heldout",
        rooms=("attic",),
        textures=("marble", "cells"),
        photos=PHOTOS["heldout"],
        lighting=("area",),
        photo_fraction=0.5,
    ),
}
# One-factor variants of the training style, for measuring what each factor costs (docs/results/scenes): every
# scene lit by point lights (no flat or ambient-only scenes), or a level camera (no pitch or roll).
STYLES["random-point"] = dataclasses.replace(STYLES["random"], name="random-point", lighting=("point",))
STYLES["random-level"] = dataclasses.replace(STYLES["random"], name="random-level", pitch_deg=0.0, roll_deg=0.0)
# The held-out scenes through a level camera (evaluation only): the held-out style's gap without the camera's tilt.
STYLES["heldout-level"] = dataclasses.replace(STYLES["heldout"], name="heldout-level", pitch_deg=0.0, roll_deg=0.0)


def check_style(style: str) -> Style:
    if style not in STYLES:
        raise ValueError(f"unknown scene style {style!r}: choose one of classic, {', '.join(STYLES)}")
    return STYLES[style]


@dataclasses.dataclass(frozen=True)
class Surface:
    """A surface's texture: procedural `kind` (or "photo" with `photo` naming the image), colours, metric scale."""

    kind: str
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    scale: float  # metres per texture period (a photograph: metres per image width)
    axis: int = 0
    phase: tuple[float, float, float] = (0.0, 0.0, 0.0)
    photo: str | None = None
    angle: float = 0.0  # rotation of a planar texture in its plane, rad
    warp: float = 0.0  # amplitude of the sinusoidal warp of a photograph's coordinates, in periods


@dataclasses.dataclass(frozen=True)
class Cell:
    """An axis-aligned part of the room, [lo, hi] in the camera-centred world frame, with its surfaces."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    walls: tuple[Surface, Surface]  # walls facing ±x, walls facing ±z
    floor: Surface
    ceiling: Surface


@dataclasses.dataclass(frozen=True)
class Solid:
    """A box (`kind` box, yaw about +y), sphere (half[0] is the radius) or vertical pillar (half[0] radius)."""

    kind: str
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw: float
    surface: Surface


@dataclasses.dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    color: tuple[float, float, float]
    power: float  # intensity at 1 m before the fall-off
    shadows: bool = False


@dataclasses.dataclass(frozen=True)
class RandomScene:
    """A randomised room; `lo`/`hi` bound it; `up` is the world's up in the camera frame's rotation `rotation`."""

    cells: tuple[Cell, ...]
    solids: tuple[Solid, ...]
    lights: tuple[Light, ...]
    lighting: str
    ambient: float
    ambient_color: tuple[float, float, float]
    exposure: float
    gamma: float
    rotation: tuple[tuple[float, float, float], ...]  # world = R · camera (pitch, roll)
    ceiling_plane: tuple[float, float, float, float] | None  # (a, b, c, h): ceiling y = h + a·x + c·z; b unused
    factors: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False, hash=False)

    @property
    def lo(self) -> tuple[float, float, float]:
        return tuple(float(min(c.lo[k] for c in self.cells)) for k in range(3))

    @property
    def hi(self) -> tuple[float, float, float]:
        return tuple(float(max(c.hi[k] for c in self.cells)) for k in range(3))

    def floor_area(self) -> float:
        """The floor area (m²) of the room's cells, their overlaps counted once (inclusion-exclusion of pairs)."""
        area = sum((c.hi[0] - c.lo[0]) * (c.hi[2] - c.lo[2]) for c in self.cells)
        for i, a in enumerate(self.cells):
            for b in self.cells[i + 1 :]:
                dx = min(a.hi[0], b.hi[0]) - max(a.lo[0], b.lo[0])
                dz = min(a.hi[2], b.hi[2]) - max(a.lo[2], b.lo[2])
                area -= max(dx, 0.0) * max(dz, 0.0)
        return float(area)


# --------------------------------------------------------------------------------------------------------------------
# Drawing a scene
def _color(rng: np.random.Generator, lo: float = 0.12, hi: float = 0.95) -> tuple[float, float, float]:
    base = rng.uniform(lo, hi)
    tint = rng.uniform(-0.3, 0.3, size=3)
    return tuple(float(c) for c in np.clip(base + tint, 0.03, 1.0))


def _surface(rng: np.random.Generator, style: Style, *, kinds: tuple[str, ...] | None = None) -> Surface:
    c1 = _color(rng)
    c2 = tuple(float(np.clip(c * rng.uniform(0.3, 0.85), 0.02, 1.0)) for c in c1)
    if rng.random() < style.photo_fraction:
        photo = str(rng.choice(style.photos))
        tint = tuple(float(v) for v in np.clip(rng.uniform(0.6, 1.25, size=3), 0.0, 1.3))
        return Surface(
            kind="photo",
            color=tint,
            color2=c2,
            scale=float(math.exp(rng.uniform(math.log(0.3), math.log(3.0)))),
            photo=photo,
            angle=float(rng.uniform(0, 2 * np.pi)),
            warp=float(rng.uniform(0.0, 0.08)),
            phase=tuple(float(p) for p in rng.uniform(0, 2 * np.pi, size=3)),
            axis=int(rng.integers(0, 2)),
        )
    kind = str(rng.choice(kinds if kinds is not None else style.textures))
    return Surface(
        kind=kind,
        color=c1,
        color2=c2,
        scale=float(math.exp(rng.uniform(math.log(0.05), math.log(2.0)))),
        axis=int(rng.integers(0, 3)),
        phase=tuple(float(p) for p in rng.uniform(0, 2 * np.pi, size=3)),
        angle=float(rng.uniform(0, 2 * np.pi)),
    )


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _room_cells(rng: np.random.Generator, room: str) -> tuple[list[tuple[np.ndarray, np.ndarray]], float | None]:
    """Cells (lo, hi) of a room with its floor at y = 0 and the camera's cell first; and an attic's slope."""
    if room == "box":
        w, d = _log_uniform(rng, 1.5, 15.0), _log_uniform(rng, 1.5, 15.0)
        h = rng.uniform(2.1, 3.6)
        return [(np.array([0, 0, 0.0]), np.array([w, h, d]))], None
    if room == "hall":
        w, d = rng.uniform(6.0, 15.0), rng.uniform(6.0, 15.0)
        return [(np.array([0, 0, 0.0]), np.array([w, rng.uniform(4.0, 8.0), d]))], None
    if room == "corridor":
        width, length = rng.uniform(1.2, 2.6), rng.uniform(6.0, 15.0)
        h = rng.uniform(2.2, 3.2)
        cells = [(np.array([0, 0, 0.0]), np.array([width, h, length]))]
        if rng.random() < 0.5:  # a crossing corridor: a T or a cross
            z0 = rng.uniform(1.0, length - 1.0 - width)
            x0 = -rng.uniform(1.0, 6.0) if rng.random() < 0.5 else 0.0
            cells.append((np.array([x0, 0, z0]), np.array([width + rng.uniform(1.0, 6.0), h, z0 + width])))
        return cells, None
    if room == "l-shape":
        wa, da = _log_uniform(rng, 3.0, 15.0), _log_uniform(rng, 1.5, 6.0)
        wb, db = rng.uniform(1.5, max(1.6, 0.7 * wa)), da + _log_uniform(rng, 1.5, 9.0)
        h = rng.uniform(2.2, 3.8)
        return [(np.array([0, 0, 0.0]), np.array([wa, h, da])), (np.array([0, 0, 0.0]), np.array([wb, h, db]))], None
    if room == "connected":
        wa, d = _log_uniform(rng, 2.0, 9.0), _log_uniform(rng, 2.5, 10.0)
        wall = rng.uniform(0.1, 0.3)
        wb = _log_uniform(rng, 2.0, 9.0)
        ha, hb = rng.uniform(2.3, 3.6), rng.uniform(2.3, 3.6)
        door_w = rng.uniform(0.8, min(2.4, d - 0.4))
        z0 = rng.uniform(0.2, d - door_w - 0.2)
        door_h = min(rng.uniform(2.0, 2.5), ha - 0.05, hb - 0.05)
        return [
            (np.array([0, 0, 0.0]), np.array([wa, ha, d])),
            (np.array([wa + wall, 0, 0.0]), np.array([wa + wall + wb, hb, d])),
            (np.array([wa - 0.01, 0, z0]), np.array([wa + wall + 0.01, door_h, z0 + door_w])),
        ], None
    if room == "attic":
        base = [_room_cells(rng, "box")[0][0]]
        if rng.random() < 0.5:
            base = _room_cells(rng, "l-shape")[0]
        return base, float(rng.uniform(0.25, 0.7))  # rise per metre of the sloped ceiling
    raise ValueError(f"unknown room type {room!r}")


def random_scene(seed: int | tuple[int, ...], style: str = "random") -> RandomScene:
    """A randomised indoor scene of `style` (a name of STYLES: "random", the training style; "heldout"; their variants),
    deterministic for `seed`."""
    st = check_style(style)
    rng = np.random.default_rng(seed)
    room = str(rng.choice(st.rooms))
    cells, slope = _room_cells(rng, room)
    first_lo, first_hi = cells[0]
    # The camera: anywhere in the first cell, 0.4 m from its walls, 0.3-2.5 m high and 0.3 m under the ceiling.
    cam_x = rng.uniform(first_lo[0] + 0.4, first_hi[0] - 0.4)
    cam = np.array([cam_x, 0.0, rng.uniform(first_lo[2] + 0.4, first_hi[2] - 0.4)])
    ceiling_plane = None
    if slope is not None:
        # Ceiling y = h + s·(cos φ·x + sin φ·z) over the footprint, at least 2.0 m above the floor everywhere.
        phi = rng.uniform(0, 2 * np.pi)
        a, c = slope * math.cos(phi), slope * math.sin(phi)
        corners = [(x, z) for lo, hi in cells for x in (lo[0], hi[0]) for z in (lo[2], hi[2])]
        low = min(a * x + c * z for x, z in corners)
        h0 = rng.uniform(2.0, 2.8) - low
        for k, (lo, hi) in enumerate(cells):  # cells reach above the plane so that the plane is the ceiling
            top = max(h0 + a * x + c * z for x in (lo[0], hi[0]) for z in (lo[2], hi[2]))
            cells[k] = (lo, np.array([hi[0], top + 0.5, hi[2]]))
        local_ceiling = h0 + a * cam[0] + c * cam[2]
    else:
        local_ceiling = first_hi[1]
    cam[1] = min(rng.uniform(0.3, 2.5), local_ceiling - 0.3)
    # World frame centred on the camera.
    shifted = [(lo - cam, hi - cam) for lo, hi in cells]
    if slope is not None:
        ceiling_plane = (a, 0.0, c, float(h0 - cam[1] + a * cam[0] + c * cam[2]))
    wall_surfaces = (_surface(rng, st), _surface(rng, st))
    floor_kinds = tuple(k for k in ("checker", "planks", "noise", "bricks", "plain") if k in st.textures) or None
    floor = _surface(rng, st, kinds=floor_kinds)
    ceiling = _surface(rng, st, kinds=tuple(k for k in ("plain", "noise") if k in st.textures) or None)
    cell_objs = []
    for k, (lo, hi) in enumerate(shifted):
        own = rng.random() < 0.4 and k > 0  # a second room may have walls of its own
        walls = (_surface(rng, st), _surface(rng, st)) if own else wall_surfaces
        cell_objs.append(Cell(tuple(map(float, lo)), tuple(map(float, hi)), walls, floor, ceiling))
    solids = _furnish(rng, st, shifted)
    lighting = str(rng.choice(st.lighting))
    lights = _lights(rng, lighting, shifted, st, ceiling_plane)
    pitch, roll = rng.uniform(-st.pitch_deg, st.pitch_deg), rng.uniform(-st.roll_deg, st.roll_deg)
    rot = _pitch_roll(pitch, roll)
    ambient = {
        "flat": 1.0,
        "ambient": rng.uniform(0.55, 1.0),
        "point": rng.uniform(0.04, 0.4),
        "area": rng.uniform(0.05, 0.35),
    }[lighting]
    ambient_color = tuple(float(v) for v in np.clip(1.0 + rng.uniform(-0.15, 0.15, size=3), 0.7, 1.2))
    exposure = float(rng.uniform(0.7, 1.5)) if lighting != "flat" else 1.0
    gamma = float(rng.uniform(1.0, 2.2))
    surfaces = [wall_surfaces[0], wall_surfaces[1], floor, ceiling] + [s.surface for s in solids]
    factors = {
        "style": style,
        "room": room,
        "cells": len(cells),
        "floor_area_m2": None,
        "ceiling_max_m": float(max(hi[1] for _, hi in cells)) if slope is None else None,
        "sloped_ceiling": slope is not None,
        "camera_height_m": float(cam[1]),
        "pitch_deg": float(pitch),
        "roll_deg": float(roll),
        "objects": {kind: sum(s.kind == kind for s in solids) for kind in ("box", "sphere", "pillar")},
        "lighting": lighting,
        "lights": len(lights),
        "shadows": any(li.shadows for li in lights),
        "textures": sorted({s.photo if s.kind == "photo" else s.kind for s in surfaces}),
        "exposure": exposure,
        "gamma": gamma,
    }
    scene = RandomScene(
        cells=tuple(cell_objs),
        solids=tuple(solids),
        lights=tuple(lights),
        lighting=lighting,
        ambient=float(ambient),
        ambient_color=ambient_color,
        exposure=exposure,
        gamma=gamma,
        rotation=tuple(tuple(float(v) for v in row) for row in rot),
        ceiling_plane=ceiling_plane,
        factors=factors,
    )
    factors["floor_area_m2"] = scene.floor_area()
    return scene


def _pitch_roll(pitch_deg: float, roll_deg: float) -> np.ndarray:
    p, q = math.radians(pitch_deg), math.radians(roll_deg)
    r_pitch = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    r_roll = np.array([[math.cos(q), -math.sin(q), 0], [math.sin(q), math.cos(q), 0], [0, 0, 1]])
    return r_pitch @ r_roll


def _furnish(rng: np.random.Generator, st: Style, cells) -> list[Solid]:
    """Furniture, tables, spheres, pillars and clutter inside the cells, none within 0.35 m of the camera."""
    solids: list[Solid] = []
    amount = rng.choice(["empty", "sparse", "furnished", "cluttered"], p=[0.1, 0.3, 0.4, 0.2])
    n_big = {
        "empty": 0,
        "sparse": int(rng.integers(1, 4)),
        "furnished": int(rng.integers(3, 9)),
        "cluttered": int(rng.integers(6, 13)),
    }[amount]
    n_small = {
        "empty": 0,
        "sparse": int(rng.integers(0, 3)),
        "furnished": int(rng.integers(0, 6)),
        "cluttered": int(rng.integers(6, 13)),
    }[amount]

    def spot(cell, r: float, margin: float = 0.35):
        lo, hi = cell
        if lo[0] + r >= hi[0] - r or lo[2] + r >= hi[2] - r:
            return None
        for _ in range(12):
            x, z = rng.uniform(lo[0] + r, hi[0] - r), rng.uniform(lo[2] + r, hi[2] - r)
            if math.hypot(x, z) > r + margin:
                return float(x), float(z)
        return None

    def pick():
        return cells[int(rng.integers(0, len(cells)))] if rng.random() < 0.3 else cells[0]

    tops: list[tuple[float, float, float, float]] = []  # (x, z, y_top, half-size) where clutter may stand
    for _ in range(n_big):
        cell = pick()
        floor_y, ceil_y = cell[0][1], cell[1][1]
        kind = rng.choice(["box", "table", "sphere", "pillar"], p=[0.6, 0.15, 0.12, 0.13])
        if kind == "box":
            hx, hz = rng.uniform(0.15, 1.3, size=2)
            hy = min(rng.uniform(0.15, 1.2), 0.45 * (ceil_y - floor_y))
            if rng.random() < 0.4:  # against a wall, aligned with it
                p = spot(cell, max(hx, hz))
                if p is None:
                    continue
                side = int(rng.integers(0, 4))
                x = [cell[0][0] + hx, cell[1][0] - hx, p[0], p[0]][side]
                z = [p[1], p[1], cell[0][2] + hz, cell[1][2] - hz][side]
                yaw = 0.0
                if abs(x) <= hx + 0.35 and abs(z) <= hz + 0.35:
                    continue
            else:
                p = spot(cell, math.hypot(hx, hz))
                if p is None:
                    continue
                (x, z), yaw = p, float(rng.uniform(0, np.pi / 2))
            solids.append(Solid("box", (x, floor_y + hy, z), (float(hx), float(hy), float(hz)), yaw, _surface(rng, st)))
            tops.append((x, z, floor_y + 2 * hy, min(hx, hz)))
        elif kind == "table":
            hx, hz = rng.uniform(0.25, 1.0, size=2)
            height = rng.uniform(0.4, 1.1)
            p = spot(cell, math.hypot(hx, hz))
            if p is None:
                continue
            x, z = p
            yaw = float(rng.uniform(0, np.pi / 2))
            surf = _surface(rng, st)
            solids.append(Solid("box", (x, floor_y + height - 0.025, z), (float(hx), 0.025, float(hz)), yaw, surf))
            c, s = math.cos(yaw), math.sin(yaw)
            for sx in (-1, 1):
                for sz in (-1, 1):
                    lx, lz = sx * (hx - 0.06), sz * (hz - 0.06)
                    wx, wz = x + c * lx + s * lz, z - s * lx + c * lz
                    solids.append(
                        Solid(
                            "box", (wx, floor_y + (height - 0.05) / 2, wz), (0.03, (height - 0.05) / 2, 0.03), yaw, surf
                        )
                    )
            tops.append((x, z, floor_y + height, min(hx, hz)))
        elif kind == "sphere":
            rad = rng.uniform(0.12, 0.7)
            p = spot(cell, rad, margin=0.3)
            if p is None:
                continue
            y = floor_y + rad if rng.random() < 0.6 else rng.uniform(floor_y + rad, max(floor_y + rad, ceil_y - rad))
            if math.sqrt(p[0] ** 2 + y**2 + p[1] ** 2) < rad + 0.3:
                continue
            solids.append(Solid("sphere", (p[0], float(y), p[1]), (float(rad),) * 3, 0.0, _surface(rng, st)))
        else:
            rad = rng.uniform(0.08, 0.4)
            p = spot(cell, rad, margin=0.4)
            if p is not None:
                solids.append(Solid("pillar", (p[0], 0.0, p[1]), (float(rad),) * 3, 0.0, _surface(rng, st)))
    for _ in range(n_small):  # clutter: small boxes and balls, on the floor or on a top
        size = rng.uniform(0.04, 0.3)
        if tops and rng.random() < 0.5:
            x, z, y0, r = tops[int(rng.integers(0, len(tops)))]
            x, z = x + rng.uniform(-0.6, 0.6) * r, z + rng.uniform(-0.6, 0.6) * r
        else:
            cell = pick()
            p = spot(cell, size, margin=0.3)
            if p is None:
                continue
            (x, z), y0 = p, cell[0][1]
        if math.sqrt(x * x + z * z + (y0 + size) ** 2) < size * 1.8 + 0.3:
            continue
        if rng.random() < 0.6:
            half = tuple(float(v) for v in size * rng.uniform(0.4, 1.0, size=3))
            solids.append(Solid("box", (x, y0 + half[1], z), half, float(rng.uniform(0, np.pi / 2)), _surface(rng, st)))
        else:
            solids.append(Solid("sphere", (x, y0 + size, z), (float(size),) * 3, 0.0, _surface(rng, st)))
    return solids


def _lights(rng: np.random.Generator, lighting: str, cells, st: Style, plane) -> list[Light]:
    if lighting in ("flat", "ambient"):
        return []
    lights = []
    count = int(rng.integers(1, 4)) if lighting == "point" else int(rng.integers(1, 3))
    shadows = lighting == "point" and rng.random() < st.shadow_fraction
    roomy = [c for c in cells if min(c[1][0] - c[0][0], c[1][2] - c[0][2]) > 0.6]  # not a doorway
    for k in range(count):
        lo, hi = cells[0] if k == 0 else roomy[int(rng.integers(0, len(roomy)))]
        x, z = rng.uniform(lo[0] + 0.2, hi[0] - 0.2), rng.uniform(lo[2] + 0.2, hi[2] - 0.2)
        top = hi[1] if plane is None else plane[3] + plane[0] * x + plane[2] * z
        under_ceiling = lighting == "area" or rng.random() < 0.7
        y = top - rng.uniform(0.1, 0.6) if under_ceiling else rng.uniform(lo[1] + 0.5, top - 0.1)
        color = tuple(float(v) for v in np.clip(1.0 + rng.uniform(-0.35, 0.35, size=3), 0.4, 1.4))
        power = _log_uniform(rng, 0.6, 3.0) * (1.0 + 0.1 * (hi[0] - lo[0]))
        if lighting == "area":  # a panel of 2 x 2 samples, 0.3-1.2 m wide, soft (no shadows)
            w = rng.uniform(0.3, 1.2)
            for dx in (-w / 2, w / 2):
                for dz in (-w / 2, w / 2):
                    lights.append(Light((float(x + dx), float(y), float(z + dz)), color, power / 4))
        else:
            lights.append(Light((float(x), float(y), float(z)), color, power, shadows=bool(shadows and k == 0)))
    return lights


# --------------------------------------------------------------------------------------------------------------------
# Ray casting (origins o (n, 3), unit directions d (n, 3))
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (n, 3) or (1, 3) arrays (a matrix-vector product when one has one row)."""
    if a.shape[0] == 1:
        return b @ a[0]
    if b.shape[0] == 1:
        return a @ b[0]
    return np.einsum("ij,ij->i", a, b)


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    """1 / d with zero components replaced by a tiny number: slab tests then need no inf or NaN handling."""
    return 1.0 / np.where(d == 0.0, 1e-300, d)


def _room_exit(scene: RandomScene, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exit distance of rays from the origin out of the union of cells (and under the ceiling plane), the cell
    whose face it leaves by (−1: the ceiling plane) and that face's axis."""
    n = len(d)
    inv = _safe_inverse(d)
    pos = inv > 0
    t_in, t_out, out_axis = [], [], []
    for c in scene.cells:  # per cell: the slab interval along each ray
        lo, hi = np.asarray(c.lo), np.asarray(c.hi)
        near = np.where(pos, lo, hi) * inv
        far = np.where(pos, hi, lo) * inv
        t_in.append(near.max(axis=1))
        ax = far.argmin(axis=1)
        out_axis.append(ax)
        t_out.append(far[np.arange(n), ax])
    t_in, t_out, out_axis = np.stack(t_in), np.stack(t_out), np.stack(out_axis)  # (cells, n)
    inside = (t_in <= 0) & (t_out > 0)
    cand = np.where(inside, t_out, -np.inf)
    cell = cand.argmax(axis=0)
    t_exit = cand[cell, np.arange(n)]
    for _ in range(len(scene.cells) - 1):  # extend through every cell the ray enters before leaving the run so far
        cont = (t_in <= t_exit[None] + 1e-9) & (t_out > t_exit[None] + 1e-12)
        if not cont.any():
            break
        cand = np.where(cont, t_out, -np.inf)
        best = cand.argmax(axis=0)
        value = cand[best, np.arange(n)]
        better = value > t_exit
        cell = np.where(better, best, cell)
        t_exit = np.where(better, value, t_exit)
    axis = out_axis[cell, np.arange(n)]
    if scene.ceiling_plane is not None:
        a, _, c, h = scene.ceiling_plane
        rise = d[:, 1] - a * d[:, 0] - c * d[:, 2]  # d/dt of (y − ceiling(x, z)); the origin is under it (−h < 0)
        t_plane = np.where(rise > 0, h / np.where(rise > 0, rise, 1.0), np.inf)
        under = t_plane < t_exit
        t_exit = np.where(under, t_plane, t_exit)
        cell = np.where(under, -1, cell)
        axis = np.where(under, 1, axis)
    return t_exit, cell, axis


def _box_local(s: Solid) -> np.ndarray:
    c, sn = math.cos(s.yaw), math.sin(s.yaw)
    return np.array([[c, 0, sn], [0, 1, 0], [-sn, 0, c]])  # world = R · local


def _solid_hit(s: Solid, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Nearest positive hit distance (inf on a miss) of rays o + t·d (o (n, 3) or (1, 3)) with a solid, and a
    box's entry axis."""
    center = np.asarray(s.center)
    if s.kind == "box":
        rot = _box_local(s)
        o_l, d_l = (o - center) @ rot, d @ rot
        h = np.asarray(s.half)
        inv = _safe_inverse(d_l)
        t1, t2 = (-h - o_l) * inv, (h - o_l) * inv
        tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
        ax = tn.argmax(axis=1)
        t_near = tn[np.arange(len(d)), ax]
        hit = (t_near <= tf.min(axis=1)) & (t_near > 0)
        return np.where(hit, t_near, np.inf), ax
    r = s.half[0]
    if s.kind == "sphere":
        oc = o - center
        b = _dot(oc, d)
        disc = b * b - (np.sum(oc * oc, axis=1) - r * r)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        return np.where((disc >= 0) & (t > 0), t, np.inf), None
    ox, oz = o[:, 0] - center[0], o[:, 2] - center[2]  # pillar: infinite vertical cylinder, cut by the room
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = ox * d[:, 0] + oz * d[:, 2]
    disc = b * b - a * (ox * ox + oz * oz - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-300)
    return np.where((disc >= 0) & (a > 0) & (t > 0), t, np.inf), None


def _bound(s: Solid) -> tuple[np.ndarray, float] | None:
    """A bounding sphere (centre, radius) for culling; None for the unbounded pillar."""
    if s.kind == "pillar":
        return None
    return np.asarray(s.center), float(np.linalg.norm(s.half)) if s.kind == "box" else s.half[0]


def _may_hit(bound, o: np.ndarray, d: np.ndarray, t_max: np.ndarray | None = None) -> np.ndarray:
    """Indices of the rays that pass within the bounding sphere (before t_max)."""
    center, radius = bound
    oc = center - o
    b = _dot(oc, d)
    dist2 = np.sum(oc * oc, axis=1) - b * b
    ok = (dist2 <= radius * radius) & (b + radius > 0)
    if t_max is not None:
        ok &= b - radius < t_max
    return np.nonzero(ok)[0]


def _normals(scene: RandomScene, d, t, cell, axis, obj, box_axis):
    """Unit normals (facing the camera), hit points, texture points and the hits grouped per surface."""
    n = len(d)
    p = t[:, None] * d
    normal = np.zeros((n, 3))
    tex = p.copy()
    groups = []
    room = obj < 0
    plane = scene.ceiling_plane
    sel = np.nonzero(room & (cell >= 0))[0]
    normal[sel, axis[sel]] = -np.sign(d[sel, axis[sel]])
    if plane is not None:
        sp = np.nonzero(room & (cell < 0))[0]
        nrm = np.array([plane[0], -1.0, plane[2]])
        normal[sp] = nrm / np.linalg.norm(nrm)
    for k, c in enumerate(scene.cells):
        for code, surf in (("wx", c.walls[0]), ("wz", c.walls[1]), ("floor", c.floor), ("ceiling", c.ceiling)):
            m = room & (cell == k)
            if code == "wx":
                m &= axis == 0
            elif code == "wz":
                m &= axis == 2
            elif code == "floor":
                m &= (axis == 1) & (d[:, 1] < 0)
            else:
                m &= (axis == 1) & (d[:, 1] > 0)
            groups.append((np.nonzero(m)[0], surf))
    if plane is not None:
        groups.append((np.nonzero(room & (cell < 0))[0], scene.cells[0].ceiling))
    for j, s in enumerate(scene.solids):
        sel = np.nonzero(obj == j)[0]
        if not len(sel):
            continue
        center = np.asarray(s.center)
        if s.kind == "box":
            rot = _box_local(s)
            idx, ax = box_axis[j]
            ax_sel = ax[np.searchsorted(idx, sel)]
            d_l = d[sel] @ rot
            n_l = np.zeros((len(sel), 3))
            n_l[np.arange(len(sel)), ax_sel] = -np.sign(d_l[np.arange(len(sel)), ax_sel])
            normal[sel] = n_l @ rot.T
            tex[sel] = (p[sel] - center) @ rot
        elif s.kind == "sphere":
            tex[sel] = p[sel] - center
            normal[sel] = tex[sel] / s.half[0]
        else:
            q = p[sel] - center
            q[:, 1] = 0.0
            normal[sel] = q / s.half[0]
        groups.append((sel, s))
    return normal, p, tex, groups


def render_random_rays(scene: RandomScene, rays: np.ndarray, *, chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast unit camera-frame rays (..., 3) from the camera: RGB (..., 3) float32 in [0, 1], depth (...) m."""
    rays = np.asarray(rays, dtype=np.float64)
    shape = rays.shape[:-1]
    flat = rays.reshape(-1, 3) @ np.asarray(scene.rotation).T  # camera → world
    rgb = np.empty((len(flat), 3), dtype=np.float32)
    depth = np.empty(len(flat), dtype=np.float32)
    for s in range(0, len(flat), chunk):
        rgb[s : s + chunk], depth[s : s + chunk] = _render_chunk(scene, flat[s : s + chunk])
    return rgb.reshape(shape + (3,)), depth.reshape(shape)


def cast(scene: RandomScene, d: np.ndarray):
    """Distances, hit object (−1: the room; else the solid's index), room cell and face axis, boxes' entry axes."""
    t, cell, axis = _room_exit(scene, d)
    obj = np.full(len(d), -1)
    box_axis = {}
    zero = np.zeros((1, 3))
    bounds = [_bound(s) for s in scene.solids]
    bounded = [j for j, bd in enumerate(bounds) if bd is not None]
    if bounded:  # every bounding sphere's test in one matrix product: b = d · c for each ray and centre
        centers = np.array([bounds[j][0] for j in bounded])
        radii = np.array([bounds[j][1] for j in bounded])
        b_all = d @ centers.T
        dist2 = np.sum(centers * centers, axis=1)[None] - b_all * b_all
        near = (dist2 <= radii * radii) & (b_all + radii > 0)
        column = {j: k for k, j in enumerate(bounded)}
    for j, s in enumerate(scene.solids):
        if bounds[j] is None:
            idx = np.arange(len(d))
        else:
            k = column[j]
            idx = np.nonzero(near[:, k] & (b_all[:, k] - radii[k] < t))[0]
        if not len(idx):
            continue
        tj, ax = _solid_hit(s, zero, d[idx])
        if ax is not None:
            box_axis[j] = (idx, ax)
        closer = tj < t[idx]
        t[idx[closer]] = tj[closer]
        obj[idx[closer]] = j
    return t, obj, cell, axis, box_axis


def _render_chunk(scene: RandomScene, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t, obj, cell, axis, box_axis = cast(scene, d)
    normal, p, tex, groups = _normals(scene, d, t, cell, axis, obj, box_axis)
    albedo = np.zeros((len(d), 3), dtype=np.float32)
    for sel, item in groups:
        if len(sel):
            surf = item if isinstance(item, Surface) else item.surface
            albedo[sel] = _texture(surf, tex[sel].astype(np.float32), normal[sel])
    light = _shade(scene, p, normal)
    rgb = np.clip(albedo * light * scene.exposure, 0.0, 1.0) ** (1.0 / scene.gamma)
    return rgb.astype(np.float32), t.astype(np.float32)


def _shade(scene: RandomScene, p: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Irradiance (n, 3): ambient plus each light's Lambertian term with an inverse-square fall-off and shadows."""
    amb = scene.ambient * np.asarray(scene.ambient_color, dtype=np.float32)
    out = np.broadcast_to(amb, p.shape).astype(np.float32).copy()
    if scene.lighting == "flat":
        return np.ones_like(out)
    for li in scene.lights:
        to_l = np.asarray(li.position) - p
        dist = np.linalg.norm(to_l, axis=1)
        dirs = to_l / np.maximum(dist, 1e-9)[:, None]
        lam = np.clip(np.sum(normal * dirs, axis=1), 0.0, 1.0)
        if li.shadows:
            lam = lam * _unoccluded(scene, p + 1e-4 * normal, dirs, dist)
        gain = li.power * lam / (1.0 + dist * dist / 4.0)
        out += gain[:, None].astype(np.float32) * np.asarray(li.color, dtype=np.float32)
    return out


def _unoccluded(scene: RandomScene, o: np.ndarray, d: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """1 where the segment to the light meets no solid (the room's own walls do not cast shadows), else 0."""
    free = np.ones(len(o), dtype=np.float32)
    for s in scene.solids:
        bound = _bound(s)
        if bound is None:
            idx = np.arange(len(o))
        else:
            idx = _may_hit(bound, o, d, dist)
        if not len(idx):
            continue
        t, _ = _solid_hit(s, o[idx], d[idx])
        free[idx[t < dist[idx]]] = 0.0
    return free


# --------------------------------------------------------------------------------------------------------------------
# Textures
@functools.cache
def _photo(name: str) -> np.ndarray:
    """A scikit-image sample photograph as float32 RGB (h, w, 3) in [0, 1], at most 256 pixels a side."""
    import cv2
    from PIL import Image  # a dependency of scikit-image; cv2's libpng warns about these files' colour profiles

    spec = importlib.util.find_spec("skimage")
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(
            "the randomised scenes texture surfaces with scikit-image's sample photographs: pip install scikit-image"
        )
    path = Path(spec.origin).parent / "data" / f"{name}{_PHOTO_SUFFIX.get(name, '.png')}"
    try:
        with Image.open(path) as im:
            image = np.asarray(im.convert("RGB"))
    except OSError as err:
        raise FileNotFoundError(f"scikit-image's sample photograph {path} is missing or unreadable: {err}") from None
    scale = 256 / max(image.shape[:2])
    if scale < 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    rgb = image.astype(np.float32) / 255.0
    rgb.setflags(write=False)
    return rgb


def _plane_uv(surf: Surface, p: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar texture coordinates (metres): the two axes across the dominant normal, rotated by the angle."""
    dominant = np.abs(normal).argmax(axis=1)
    u = np.where(dominant == 0, p[:, 2], p[:, 0])
    v = np.where(dominant == 1, p[:, 2], p[:, 1])
    c, s = math.cos(surf.angle), math.sin(surf.angle)
    return c * u - s * v, s * u + c * v


def _mirror(x: np.ndarray) -> np.ndarray:
    """A triangle wave of period 2 in [0, 1]: mirrored tiling without seams."""
    x = np.mod(x, 2.0)
    return 1.0 - np.abs(x - 1.0)


def _texture(surf: Surface, p: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Albedo (n, 3) of a surface at points p (n, 3) with normals (n, 3)."""
    c1 = np.asarray(surf.color, dtype=np.float32)
    c2 = np.asarray(surf.color2, dtype=np.float32)
    s = surf.scale
    kind = surf.kind
    if kind == "photo":
        img = _photo(surf.photo)
        h, w = img.shape[:2]
        u, v = _plane_uv(surf, p, normal)
        u, v = u / s, v / s * (w / h)
        if surf.warp:
            u, v = (
                u + surf.warp * np.sin(2 * np.pi * v + surf.phase[0]),
                v + surf.warp * np.sin(2 * np.pi * u + surf.phase[1]),
            )
        x = _mirror(u) * (w - 1)
        y = _mirror(v) * (h - 1)
        x0, y0 = np.minimum(x.astype(np.int64), w - 2), np.minimum(y.astype(np.int64), h - 2)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
        bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
        albedo = (top * (1 - fy) + bottom * fy) * c1
        if surf.axis:  # a greyscale version of some photographs
            albedo = np.repeat(albedo.mean(axis=1, keepdims=True), 3, axis=1) * c1
        return np.clip(albedo, 0.0, 1.0).astype(np.float32)
    if kind == "plain":
        t = np.zeros(len(p), dtype=np.float32)
    elif kind == "checker":
        t = (np.floor(p[:, 0] / s) + np.floor(p[:, 1] / s) + np.floor(p[:, 2] / s)) % 2
    elif kind == "planks":
        a = 0 if surf.axis != 2 else 2
        b = 2 - a
        row = np.floor(p[:, b] / (0.4 * s))
        grain = 0.5 + 0.5 * np.sin(p[:, a] * 9.0 / s + row * 2.7 + surf.phase[0])
        seam = ((p[:, a] / (2.0 * s) + 0.37 * row) % 1.0) < 0.04
        t = 0.35 * grain + 0.65 * (row % 2) * 0.5 + seam
    elif kind == "stripes":
        t = (np.sin(p[:, surf.axis] * np.pi / s + surf.phase[0]) > 0).astype(np.float32)
    elif kind in ("noise", "marble"):
        t = np.zeros(len(p), dtype=np.float32)
        for k, ph in enumerate(surf.phase):
            w = np.array([np.cos(ph * 3 + k), 0.7 * np.sin(ph + k), np.sin(ph * 3 + k)]) / s
            t = t + np.sin(p @ w.astype(np.float32) * (1 + k) + ph)
        if kind == "marble":  # veins: a sharp function of a turbulent phase
            t = 1.0 - np.abs(np.sin(p[:, surf.axis] * np.pi / s + 2.5 * t))
            t = t**6
        else:
            t = 0.5 + t / 6.0
    elif kind == "bricks":
        u, v = _plane_uv(dataclasses.replace(surf, angle=0.0), p, normal)
        row = np.floor(v / (0.25 * s))
        col = np.floor(u / (0.5 * s) + 0.5 * (row % 2))
        mortar = ((v / (0.25 * s)) % 1.0 < 0.1) | ((u / (0.5 * s) + 0.5 * (row % 2)) % 1.0 < 0.05)
        shade = 0.25 * np.sin(col * 12.9898 + row * 78.233 + surf.phase[0]) ** 2
        t = np.where(mortar, 1.0, shade)
    elif kind == "dots":
        u, v = _plane_uv(surf, p, normal)
        fu, fv = np.mod(u / s, 1.0) - 0.5, np.mod(v / s, 1.0) - 0.5
        t = (fu * fu + fv * fv < 0.09).astype(np.float32)
    elif kind == "gradient":
        t = 0.5 + 0.5 * np.sin(p[:, surf.axis] / (4 * s) + surf.phase[0])
    elif kind == "cells":  # Voronoi cells: distance to hashed points of a grid, their edges dark
        u, v = _plane_uv(surf, p, normal)
        u, v = u / s, v / s
        iu, iv = np.floor(u), np.floor(v)
        best = np.full(len(p), np.inf)
        second = np.full(len(p), np.inf)
        for du in (-1, 0, 1):
            for dv in (-1, 0, 1):
                cu, cv = iu + du, iv + dv
                hu = np.mod(np.sin(cu * 127.1 + cv * 311.7 + surf.phase[0]) * 43758.5453, 1.0)
                hv = np.mod(np.sin(cu * 269.5 + cv * 183.3 + surf.phase[1]) * 43758.5453, 1.0)
                dist = np.hypot(cu + hu - u, cv + hv - v)
                second = np.minimum(second, np.maximum(best, dist))
                best = np.minimum(best, dist)
        t = np.clip((second - best) * 4.0, 0.0, 1.0)
    else:
        raise ValueError(f"unknown texture kind {kind!r}")
    t = np.clip(t, 0.0, 1.0).astype(np.float32)[:, None]
    return c1 * (1 - t) + c2 * t
