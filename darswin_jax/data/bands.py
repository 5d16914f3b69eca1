"""ξ bands of the paper and the draws of ξ and yaw for training (docs/reference.md#data)."""

from __future__ import annotations

import math

import numpy as np

from darswin_jax import lens

__all__ = ["XI_BANDS", "TEST_XIS", "resolve_xi_range", "draw_xi"]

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
