"""Radially symmetric lens curves: the unified camera model (docs/reference.md#lens) and the interface other
lenses plug into.

Conventions: θ is the angle of incidence from the optical axis (rad); a lens maps it to an image radius r(θ) in units
of its focal length (times `focal`). The unified model is r(θ) = f · sin θ / (cos θ + ξ): ξ = 0 is perspective,
ξ = 1 stereographic. It is valid where cos θ + ξ > 0.

All functions are pure jnp code, so they run under `jax.jit` and map over a batch of ξ with `jax.vmap`. When the
arguments are concrete (not traced) they are also validated and a bad lens raises a `ValueError` naming the problem;
under `jit` no check can run, and the caller is responsible for the range (the data and training code validate ξ
bands before tracing).
"""

from __future__ import annotations

import abc
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

# The field of view of every experiment in the paper (docs/reference.md#lens): θ_max = 87.5°.
DEFAULT_FOV_DEG = 175.0


def _concrete(x) -> np.ndarray | None:
    """The value of `x` as a numpy array, or None when it is traced inside a transformation."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError):
        return None


def _check_xi(xi) -> None:
    xi_v = _concrete(xi)
    if xi_v is not None:
        if not np.all(np.isfinite(xi_v)):
            raise ValueError(f"lens parameter xi must be finite, got {xi_v!r}")
        if np.any(xi_v < 0):
            raise ValueError(f"lens parameter xi must be >= 0 (unified camera model), got {float(np.min(xi_v))}")


def check_lens(xi, fov_deg=DEFAULT_FOV_DEG) -> None:
    """Raise ValueError unless the unified lens ξ is valid over the field of view `fov_deg` (degrees).

    Valid means: ξ finite and >= 0, 0 < FOV < 360, and cos(FOV/2) + ξ > 0 (the image radius stays finite up to the
    rim). Traced values are not checked.
    """
    _check_xi(xi)
    xi_v = _concrete(xi)
    fov_v = _concrete(fov_deg)
    if fov_v is not None:
        if not np.all(np.isfinite(fov_v)) or np.any(fov_v <= 0) or np.any(fov_v >= 360):
            raise ValueError(f"field of view must lie in (0, 360) degrees, got {fov_v!r}")
    if xi_v is not None and fov_v is not None:
        margin = np.cos(np.deg2rad(fov_v) / 2) + xi_v
        if np.any(margin <= 1e-12):  # cos(90°) is 6e-17 in floating point: 180° at ξ = 0 is invalid
            bad = np.argmin(margin)
            raise ValueError(
                f"a {float(np.broadcast_to(fov_v, margin.shape).flat[bad]):g} deg field of view is beyond the unified "
                f"lens' valid domain at xi={float(np.broadcast_to(xi_v, margin.shape).flat[bad]):g}: cos(FOV/2) + xi "
                f"must be > 0, so that FOV < 2*arccos(-xi)"
            )
        # ξ > 1: r(θ) peaks at cos θ = −1/ξ and folds back beyond it (no inverse there).
        with np.errstate(divide="ignore"):
            fold = np.arccos(-1.0 / np.maximum(xi_v, 1.0))
        past = np.deg2rad(fov_v) / 2 >= fold
        if np.any(past):
            bad = np.argmax(np.broadcast_to(past, np.broadcast(fov_v, xi_v).shape))
            fold_deg = math.degrees(float(np.broadcast_to(fold, past.shape).flat[bad]))
            raise ValueError(
                f"the unified lens at xi={float(np.broadcast_to(xi_v, past.shape).flat[bad]):g} is not monotone over a "
                f"{float(np.broadcast_to(fov_v, past.shape).flat[bad]):g} deg field of view: r(theta) folds at theta = "
                f"{fold_deg:.6g} deg (FOV must stay below {2 * fold_deg:.6g} deg)"
            )


def unified_radius(theta, xi, focal=1.0):
    """Image radius of incidence angle θ (rad) under the unified model: focal · sin θ / (cos θ + ξ)."""
    theta = jnp.asarray(theta)
    _check_xi(xi)
    xi_v, th_v = _concrete(xi), _concrete(theta)
    if xi_v is not None and th_v is not None:
        if np.any(th_v < 0):
            raise ValueError(f"incidence angle theta must be >= 0 rad, got {float(np.min(th_v))}")
        margin = np.cos(th_v) + xi_v
        if np.any(margin <= 0):
            raise ValueError(
                f"incidence angle {float(np.max(th_v)):.6g} rad is outside the unified lens' domain at xi="
                f"{float(np.min(xi_v)):g} (needs cos(theta) + xi > 0)"
            )
    return focal * jnp.sin(theta) / (jnp.cos(theta) + xi)


def unified_angle(radius, xi, focal=1.0):
    """Incidence angle θ (rad) of image radius `radius` (closed-form inverse of `unified_radius`).

    With m = radius / focal: θ = atan(m) + asin(ξ · m / sqrt(1 + m²)).
    """
    radius = jnp.asarray(radius)
    _check_xi(xi)
    r_v, xi_v, f_v = _concrete(radius), _concrete(xi), _concrete(focal)
    if f_v is not None and np.any(f_v <= 0):
        raise ValueError(f"focal length must be > 0, got {f_v!r}")
    if r_v is not None:
        if not np.all(np.isfinite(r_v)) or np.any(r_v < 0):
            raise ValueError("image radius must be finite and >= 0")
        if xi_v is not None and f_v is not None:
            m = r_v / f_v
            s = xi_v * m / np.sqrt(1 + m * m)
            if np.any(s > 1):
                raise ValueError(
                    f"image radius {float(np.max(r_v)):.6g} is beyond the largest radius the unified lens reaches at "
                    f"xi={float(np.max(xi_v)):g} (only xi > 1 lenses have one)"
                )
    m = radius / focal
    return jnp.arctan(m) + jnp.arcsin(xi * m / jnp.sqrt(1 + m * m))


# Numpy / Python-float twins of the curves for host code: the data generator, the photo preparation and the g
# search compute on the host in float64, where jnp would compute in float32 and add a device round trip.


def unified_radius_np(theta, xi, focal=1.0):
    """Numpy (float64) twin of `unified_radius`. No checks."""
    return focal * np.sin(theta) / (np.cos(theta) + xi)


def unified_angle_np(radius, xi, focal=1.0):
    """Numpy (float64) twin of `unified_angle` (same closed form; tests check they agree).

    θ = atan(m) + asin(ξ · m / sqrt(1 + m²)), m = radius / focal. No checks.
    """
    m = radius / focal
    return np.arctan(m) + np.arcsin(xi * m / np.sqrt(1.0 + m * m))


def focal_for_fov(xi, fov_deg=DEFAULT_FOV_DEG, width=64.0):
    """Focal length (px) that inscribes the FOV circle in an image `width` px wide: (W/2)(ξ + cos θmax)/sin θmax."""
    check_lens(xi, fov_deg)
    half = jnp.deg2rad(jnp.asarray(fov_deg)) / 2
    return (width / 2) * (xi + jnp.cos(half)) / jnp.sin(half)


def focal_for_fov_np(xi: float, fov_deg: float = DEFAULT_FOV_DEG, width: float = 64.0) -> float:
    """Python-float (float64) twin of `focal_for_fov` for host code. No checks."""
    half = math.radians(fov_deg) / 2
    return (width / 2) * (xi + math.cos(half)) / math.sin(half)


class RadialLens(abc.ABC):
    """A radially symmetric, monotone lens curve r(θ), in units of the focal length.

    Subclasses implement `radius` and `angle` (its inverse) and `check`, and get `focal_for_fov`. The interface is
    where other lenses plug in; today the ring radii of the polar sampler, the k-NN tables and fisheye synthesis
    take the unified model's ξ only (`UnifiedLens`, the lens of the published model), not an arbitrary RadialLens.
    """

    @abc.abstractmethod
    def radius(self, theta):
        """r(θ) for θ in rad (focal length 1)."""

    @abc.abstractmethod
    def angle(self, radius):
        """θ(r), the inverse of `radius`."""

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:  # noqa: B027 - optional hook, default accepts every FOV
        """Raise ValueError when the lens is not valid over `fov_deg`."""

    def focal_for_fov(self, fov_deg=DEFAULT_FOV_DEG, width=64.0):
        """Focal length (px) that puts the rim θ = FOV/2 at radius width/2."""
        self.check(fov_deg)
        return (width / 2) / self.radius(jnp.deg2rad(jnp.asarray(fov_deg)) / 2)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UnifiedLens(RadialLens):
    """The unified camera model with parameter ξ (a pytree: ξ may be traced and vmapped)."""

    xi: jax.Array | float

    def radius(self, theta):
        return unified_radius(theta, self.xi)

    def angle(self, radius):
        return unified_angle(radius, self.xi)

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        check_lens(self.xi, fov_deg)

    def focal_for_fov(self, fov_deg=DEFAULT_FOV_DEG, width=64.0):
        return focal_for_fov(self.xi, fov_deg, width)


def max_angle(fov_deg=DEFAULT_FOV_DEG) -> float:
    """θ_max = FOV/2 in rad, for a concrete FOV."""
    fov = float(fov_deg)
    if not 0 < fov < 360:
        raise ValueError(f"field of view must lie in (0, 360) degrees, got {fov}")
    return math.radians(fov) / 2
