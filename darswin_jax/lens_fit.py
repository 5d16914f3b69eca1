"""Any radial lens as the unified lens that draws the same image: the ξ whose curve, scaled to the same rim, best
matches it, and the pixel error between two lenses' image radii.

A model reads a fisheye through its lens' curve normalised at the rim of its field of view, ρ(θ) = r(θ) / r(θ_max)
(the FOV circle fills the input; `lens.RadialLens.radius_ratio`). Two lenses with the same ρ draw the same image, so
the lens estimator predicts ξ of the unified lens whose ρ is closest to the camera's (`equivalent_xi`), and its
error is read in pixels of the model's input (`radius_error_px`).
"""

from __future__ import annotations

import math

import numpy as np

from darswin_jax import lens

__all__ = ["FIT_ANGLES", "XI_FIT_MAX", "equivalent_xi", "normalised_radius", "radius_error_px", "unified_normalised"]

# The angles the curves are compared at: FIT_ANGLES uniform steps up to the rim (θ_k = k θ_max / FIT_ANGLES).
FIT_ANGLES = 64
# ξ searched over [0, XI_FIT_MAX]: beyond it the normalised unified curve is within 0.1 % of its ξ → ∞ limit
# (sin θ / sin θ_max) at the 175° FOV.
XI_FIT_MAX = 50.0
_GRID = np.concatenate([np.linspace(0.0, 4.0, 401), np.geomspace(4.05, XI_FIT_MAX, 200)])
_REFINE_STEPS = 40


def _angles(fov_deg: float, n: int = FIT_ANGLES) -> np.ndarray:
    return math.radians(fov_deg) / 2 * np.arange(1, n + 1) / n


def normalised_radius(curve: lens.RadialLens, fov_deg: float = lens.DEFAULT_FOV_DEG, n: int = FIT_ANGLES) -> np.ndarray:
    """ρ(θ_k) = r(θ_k) / r(θ_max) of one lens at the comparison angles (float64 (n,)); ValueError when the lens folds
    inside the FOV."""
    curve.check(fov_deg)
    theta = _angles(fov_deg, n)
    r = np.asarray(curve.radius_np(theta), np.float64)
    return r / r[-1]


def unified_normalised(xi, fov_deg: float = lens.DEFAULT_FOV_DEG, n: int = FIT_ANGLES) -> np.ndarray:
    """ρ(θ_k) of unified lenses ξ (any shape S) → (*S, n) float64."""
    xi = np.asarray(xi, np.float64)[..., None]
    theta = _angles(fov_deg, n)
    r = lens.unified_radius_np(theta, xi)
    return r / r[..., -1:]


def _sse(xi: np.ndarray, target: np.ndarray, fov_deg: float) -> np.ndarray:
    return np.sum((unified_normalised(xi, fov_deg, target.shape[-1]) - target) ** 2, axis=-1)


def equivalent_xi(curves, fov_deg: float = lens.DEFAULT_FOV_DEG) -> np.ndarray:
    """The unified ξ in [0, XI_FIT_MAX] whose normalised curve is closest (least squares over θ ∈ (0, FOV/2]) to
    each lens' → float64 array, one per lens (a single lens or a sequence of lenses; a unified lens gives its own ξ
    back). A grid search, then a golden-section refinement in the best grid cell."""
    single = isinstance(curves, lens.RadialLens)
    curves = [curves] if single else list(curves)
    if not curves:
        return np.zeros(0)
    target = np.stack([normalised_radius(c, fov_deg) for c in curves])  # (B, n)
    sse = _sse(_GRID[None, :], target[:, None, :], fov_deg)  # (B, G)
    best = np.argmin(sse, axis=1)
    lo = _GRID[np.maximum(best - 1, 0)]
    hi = _GRID[np.minimum(best + 1, len(_GRID) - 1)]
    golden = (math.sqrt(5) - 1) / 2
    for _ in range(_REFINE_STEPS):  # the bracket shrinks by 0.618 per step: 1e-8 of a 0.02-wide cell after 40
        a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
        fa, fb = _sse(a, target, fov_deg), _sse(b, target, fov_deg)
        hi = np.where(fa < fb, b, hi)
        lo = np.where(fa < fb, lo, a)
    out = (lo + hi) / 2
    return out[0:1].reshape(()) if single else out


def radius_error_px(a: lens.RadialLens, b: lens.RadialLens, *, fov_deg: float = lens.DEFAULT_FOV_DEG,
                    size: int = 64) -> tuple[float, float]:  # fmt: skip
    """(mean, max) |ρ_a(θ) − ρ_b(θ)| over the comparison angles, in pixels of a `size`-px model input (whose FOV
    circle has radius size / 2): how far apart the two lenses put each ring of incidence angle."""
    d = np.abs(normalised_radius(a, fov_deg) - normalised_radius(b, fov_deg)) * size / 2
    return float(d.mean()), float(d.max())
