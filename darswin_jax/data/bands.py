"""ξ bands of the paper and the draws of ξ and yaw for training (docs/reference.md#data); lens families with a
range per parameter, drawn the same way (docs/lenses.md#training)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from darswin_jax import lens, lens_text

__all__ = ["XI_BANDS", "TEST_XIS", "LensFamily", "LensMixture", "draw_xi", "lens_distribution", "resolve_xi_range"]

# The paper's four training bands (inclusive ranges of the unified-lens ξ).
XI_BANDS: dict[str, tuple[float, float]] = {
    "very-low": (0.0, 0.05),
    "low": (0.2, 0.35),
    "medium": (0.5, 0.7),
    "high": (0.85, 1.0),
}

# The fixed-ξ test sets: 0, 0.05, ..., 1.0 (21 values; the paper says 20 sets, the published scripts ran
# 0..0.90).
TEST_XIS: tuple[float, ...] = tuple(round(0.05 * i, 2) for i in range(21))


def resolve_xi_range(band: str | None = None, xi_range=None) -> tuple[float, float]:
    """The (lo, hi) ξ range of a named band or a custom (lo, hi) pair; exactly one of the two must be given.

    A band name may use "-" or "_" ("very_low"). A custom range needs finite 0 <= lo <= hi <= 1 (lo == hi is a
    fixed ξ).
    """
    if band is not None and xi_range is not None:
        raise ValueError(f"give either band ({band!r}) or xi_range ({xi_range!r}), not both")
    if band is None and xi_range is None:
        raise ValueError(f"give a ξ band (one of {sorted(XI_BANDS)}) or an xi_range (lo, hi)")
    if band is not None:
        key = str(band).strip().lower().replace("_", "-")
        if key not in XI_BANDS:
            raise ValueError(f"unknown ξ band {band!r}; known bands: {', '.join(XI_BANDS)}")
        return XI_BANDS[key]
    try:
        lo, hi = (float(v) for v in xi_range)
    except (TypeError, ValueError):
        raise ValueError(f"xi_range must be a pair of numbers (lo, hi), got {xi_range!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"xi_range must be finite, got ({lo}, {hi})")
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(
            f"xi_range must satisfy 0 <= lo <= hi <= 1 (unified lens, FOV {lens.DEFAULT_FOV_DEG:g}°), got ({lo}, {hi})"
        )
    return lo, hi


def draw_xi(rng: np.random.Generator, xi_range: tuple[float, float], size: int | None = None):
    """ξ uniform in [lo, hi] (a float, or an array of `size`)."""
    lo, hi = xi_range
    return rng.uniform(lo, hi, size=size) if hi > lo else (lo if size is None else np.full(size, lo))


@dataclasses.dataclass(frozen=True)
class LensFamily:
    """A lens family and a range (lo, hi) per parameter (lo == hi: fixed), read from text by `from_spec`:
    `kb:-0.02..0.02,0..0.01,0,0`, `unified:0.5..0.7`, `equisolid` (one lens). `draw` gives a lens with every ranged
    parameter uniform in its range (float32 values, so the batch carries exactly the lens that was rendered)."""

    family: str
    ranges: tuple[tuple[float, float], ...] = ()

    @classmethod
    def from_spec(cls, spec: str) -> LensFamily:
        text = str(spec).strip()
        family, parts = lens_text.split_lens_spec(text)
        ranges = []
        for part in parts:
            lo, sep, hi = part.partition("..")
            lo = lens_text.spec_number(lo, text)
            hi = lens_text.spec_number(hi, text) if sep else lo
            if lo > hi:
                raise ValueError(f"lens family {text!r}: a range LO..HI needs LO <= HI, got {part!r}")
            ranges.append((lo, hi))
        if family in lens_text.XI_FAMILIES and ranges[0][0] < 0:
            raise ValueError(f"lens family {text!r}: the unified model's xi must be >= 0")
        return cls(family, tuple(ranges))

    def spec(self) -> str:
        """The text `from_spec` reads back to this family."""
        if not self.ranges:
            return self.family
        return f"{self.family}:" + ",".join(repr(lo) if lo == hi else f"{lo!r}..{hi!r}" for lo, hi in self.ranges)

    def _lens(self, values) -> lens.RadialLens:
        return lens_text.lens_class(self.family)(*(float(np.float32(v)) for v in values))

    def corners(self) -> list[lens.RadialLens]:
        """The lenses at the corners of the parameter box (one per distinct corner)."""
        return [self._lens(c) for c in dict.fromkeys(itertools.product(*self.ranges))]

    def centre(self) -> lens.RadialLens:
        return self._lens([(lo + hi) / 2 for lo, hi in self.ranges])

    def check(self, fov_deg: float = lens.DEFAULT_FOV_DEG) -> None:
        """ValueError (naming the lens and its fold) unless every lens of the box is monotone over `fov_deg`. For
        Kannala-Brandt r'(θ) is linear in the coefficients, so the lenses valid at a θ form a convex set and the
        corners of the box decide; the unified lens is valid for every ξ >= 0 below 180°."""
        for one in [*self.corners(), self.centre()]:
            one.check(fov_deg)

    def draw(self, rng: np.random.Generator) -> lens.RadialLens:
        """One lens: each ranged parameter uniform in its range (in order; a fixed one draws nothing)."""
        return self._lens([rng.uniform(lo, hi) if hi > lo else lo for lo, hi in self.ranges])


@dataclasses.dataclass(frozen=True)
class LensMixture:
    """Several lens families, each drawn with its weight: the lens estimator's training lenses. Text (`from_spec`):
    `mix:W*FAMILY|W*FAMILY|...`, each FAMILY a `LensFamily` text, e.g. `mix:0.6*unified:0..3|0.2*equidistant|0.2*kb:
    -0.05..0.05,-0.01..0.01,-0.002..0.002,0`. A batch of mixed families does not stack into one lens batch, so the
    loader reports each sample's lens as its equivalent unified ξ (`lens_fit.equivalent_xi`), the estimator's
    target."""

    components: tuple[tuple[float, LensFamily], ...]

    PREFIX = "mix:"

    @classmethod
    def from_spec(cls, spec: str) -> LensMixture:
        text = str(spec).strip()
        if not text.startswith(cls.PREFIX):
            raise ValueError(f"lens mixture {text!r} must start with {cls.PREFIX!r}")
        parts = [p.strip() for p in text[len(cls.PREFIX) :].split("|")]
        if not parts or not all(parts):
            raise ValueError(f"lens mixture {text!r}: expected W*FAMILY|W*FAMILY|... with no empty part")
        components = []
        for part in parts:
            weight, sep, family = part.partition("*")
            if not sep:
                raise ValueError(f"lens mixture {text!r}: part {part!r} needs a weight, W*FAMILY")
            w = lens_text.spec_number(weight, text)
            if w <= 0:
                raise ValueError(f"lens mixture {text!r}: weights must be > 0, got {weight.strip()}")
            components.append((w, LensFamily.from_spec(family)))
        return cls(tuple(components))

    def spec(self) -> str:
        return self.PREFIX + "|".join(f"{w!r}*{f.spec()}" for w, f in self.components)

    def check(self, fov_deg: float = lens.DEFAULT_FOV_DEG) -> None:
        for _, family in self.components:
            family.check(fov_deg)

    def draw(self, rng: np.random.Generator) -> lens.RadialLens:
        """One lens: a component chosen by weight, then its lens (`LensFamily.draw`)."""
        w = np.array([c[0] for c in self.components], np.float64)
        i = int(rng.choice(len(w), p=w / w.sum()))
        return self.components[i][1].draw(rng)


def lens_distribution(spec: str) -> LensFamily | LensMixture:
    """A run's `lens_family` text → its `LensFamily`, or a `LensMixture` for a `mix:` text."""
    text = str(spec).strip()
    return LensMixture.from_spec(text) if text.startswith(LensMixture.PREFIX) else LensFamily.from_spec(text)
