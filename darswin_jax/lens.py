"""Radially symmetric lens curves (docs/lenses.md): the unified camera model (docs/reference.md#lens), the
equidistant, equisolid and stereographic fisheyes, OpenCV's Kannala-Brandt fisheye model and the radial parts of
the MEI (KITTI-360) and WoodScape models (`UnifiedPolynomial`, `ThetaPolynomial`), all behind one interface,
`RadialLens`. Their text form is `lens_text`; an OpenCV calibration file as a lens is `calibration`.

Conventions: θ is the angle of incidence from the optical axis (rad); a lens maps it to an image radius r(θ) in units
of its focal length (times `focal`). The unified model is r(θ) = f · sin θ / (cos θ + ξ): ξ = 0 is perspective,
ξ = 1 stereographic. It is valid where cos θ + ξ > 0 (and, for ξ > 1, below its fold at cos θ = −1/ξ).

All functions are pure jnp code, so they run under `jax.jit` and map over a batch of lenses with `jax.vmap` (a lens
is a pytree of its parameters). When the arguments are concrete (not traced) they are also validated and a bad lens
raises a `ValueError` naming the problem; under `jit` no check can run, and the caller is responsible for the range
(the data and training code validate ξ bands before tracing). Wherever the package takes a lens, a number is the
unified model's ξ (`as_lens`).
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
            raise ValueError(f"field of view must lie in (0, 360) degrees, got {_numbers(fov_v)}")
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


def _float(x):
    """`x` as a jnp array of a floating dtype (integers and Python numbers become float32)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _float_np(x) -> np.ndarray:
    """`x` as a numpy array of its own floating dtype (float32 stays float32), else float64."""
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


class RadialLens(abc.ABC):
    """A radially symmetric lens curve r(θ), strictly increasing over its field of view, in units of the focal length.

    Subclasses are frozen dataclasses registered as pytrees, whose fields are the lens parameters: a lens with
    scalar fields is one lens, one with fields of a shared leading shape (B,) a batch that `jax.vmap` maps over.
    They implement `radius` and `angle` (its inverse) in jnp, their numpy twins `radius_np` and `angle_np` for host
    code, and `max_angle` (the largest incidence angle up to which r increases); the base class derives `check`,
    `focal_for_fov`, `focal_for_fov_np` and `radius_ratio` (the sampler's ring radii) from them. Concrete parameters
    are validated (finite, consistent shapes) by every method; traced ones are the caller's responsibility.
    """

    @abc.abstractmethod
    def radius(self, theta):
        """r(θ) for θ in rad (focal length 1)."""

    @abc.abstractmethod
    def angle(self, radius):
        """θ(r), the inverse of `radius`."""

    def radius_np(self, theta, focal=1.0):
        """Numpy twin of `radius`, times `focal`. The lenses here compute it in θ's float dtype (float64 for other
        inputs) without checks; this default goes through `radius` (float32)."""
        return focal * np.asarray(self.radius(jnp.asarray(theta)))

    def angle_np(self, radius, focal=1.0):
        """Numpy twin of `angle` for an image radius in units of `focal` (as `radius_np`: this default goes through
        `angle`)."""
        return np.asarray(self.angle(jnp.asarray(np.asarray(radius) / focal)))

    def max_angle(self) -> float:
        """The largest incidence angle (rad) up to which r(θ) increases: its fold or the end of its domain (at most
        π). Concrete, scalar parameters only. The field of view must stay below twice this angle."""
        return math.pi

    def max_radius(self) -> float:
        """The largest image radius (focal units) the lens reaches on its increasing branch, r(`max_angle()`), or
        inf where r grows without bound towards the end of its domain. Concrete, scalar parameters only."""
        return float(self.radius_np(np.float64(self.max_angle())))

    def params(self) -> dict[str, np.ndarray] | None:
        """The concrete parameters as float64 numpy arrays, validated (finite, one shape); None when traced."""
        return _lens_params(self)

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        """Raise ValueError unless the lens is valid and strictly increasing over `fov_deg` (degrees).

        For a batch of lenses every one is checked. Traced parameters or FOV are not checked.
        """
        params = self.params()
        fov = _check_fov(fov_deg)
        if params is None or fov is None:
            return
        theta_max = np.deg2rad(fov) / 2
        for one in _unbatched(self):
            limit = one.max_angle()
            if np.any(theta_max >= limit):
                raise ValueError(
                    f"{one!r} is not monotone over a {float(np.max(fov)):g} deg field of view: r(theta) folds at "
                    f"theta = {math.degrees(limit):.6g} deg (the FOV must stay below {2 * math.degrees(limit):.6g} deg)"
                )

    def focal_for_fov(self, fov_deg=DEFAULT_FOV_DEG, width=64.0):
        """Focal length (px) that puts the rim θ = FOV/2 at radius width/2 (the FOV circle inscribed)."""
        self.check(fov_deg)
        return (width / 2) / self.radius(jnp.deg2rad(jnp.asarray(fov_deg)) / 2)

    def focal_for_fov_np(self, fov_deg: float = DEFAULT_FOV_DEG, width: float = 64.0) -> float:
        """Python-float (float64) twin of `focal_for_fov` for host code (concrete parameters). No checks."""
        return (width / 2) / float(self.radius_np(np.float64(math.radians(fov_deg) / 2)))

    def radius_ratio(self, theta: np.ndarray, theta_ref: float, *, scale: float = 1.0) -> jax.Array:
        """scale · r(θ) / r(θ_ref), float32, for host-constant angles (numpy float64): the sampler's ring radii.

        A lens may override it to evaluate the constant angles' trigonometry in float64 on the host.
        """
        r = self.radius(jnp.asarray(theta, jnp.float32))
        r_ref = self.radius(jnp.float32(theta_ref))
        return (scale * r) / r_ref


def _lens_params(lens: RadialLens) -> dict[str, np.ndarray] | None:
    """The concrete fields of `lens` (validated), or None when any is traced."""
    values = {}
    for field in dataclasses.fields(lens):
        value = _concrete(getattr(lens, field.name))
        if value is None:
            return None
        values[field.name] = value
    name = type(lens).__name__
    shapes = {k: v.shape for k, v in values.items()}
    if len(set(shapes.values())) > 1:
        raise ValueError(
            f"{name} parameters must all be scalars (one lens) or share one shape (a batch), got shapes "
            + ", ".join(f"{k}: {s}" for k, s in shapes.items())
        )
    for k, v in values.items():
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} parameter {k} must be finite, got {v!r}")
    return values


def _numbers(values: np.ndarray) -> str:
    """400 or [170, 400] for a message, not array(400.)."""
    flat = [f"{float(v):g}" for v in np.ravel(values)]
    return flat[0] if np.ndim(values) == 0 else f"[{', '.join(flat)}]"


def _check_fov(fov_deg) -> np.ndarray | None:
    fov = _concrete(fov_deg)
    if fov is not None and (not np.all(np.isfinite(fov)) or np.any(fov <= 0) or np.any(fov >= 360)):
        raise ValueError(f"field of view must lie in (0, 360) degrees, got {_numbers(fov)}")
    return fov


def _unbatched(lens: RadialLens):
    """The single lenses of a concrete lens or batch, with Python-float fields."""
    params = _lens_params(lens)
    shape = next(iter(params.values())).shape if params else ()
    for idx in np.ndindex(shape):
        yield dataclasses.replace(lens, **{k: float(v[idx]) for k, v in params.items()})


def _check_theta(lens: RadialLens, theta) -> None:
    """Concrete angles must be finite and >= 0."""
    lens.params()
    th = _concrete(theta)
    if th is not None and (not np.all(np.isfinite(th)) or np.any(th < 0)):
        raise ValueError(f"incidence angle theta must be finite and >= 0 rad, got min {float(np.min(th)):.6g}")


def _check_radius(lens: RadialLens, radius) -> None:
    """Concrete radii must be finite, >= 0 and within the largest radius the (scalar, concrete) lens reaches."""
    params = lens.params()
    r = _concrete(radius)
    if r is None:
        return
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ValueError("image radius must be finite and >= 0")
    if params is not None and all(v.ndim == 0 for v in params.values()):
        one = next(_unbatched(lens))
        limit = one.max_angle()
        r_max = one.max_radius()
        if np.any(r > r_max * (1 + 1e-6)):
            raise ValueError(
                f"image radius {float(np.max(r)):.6g} is beyond the largest radius {r_max:.6g} of {one!r} "
                f"(reached at theta = {math.degrees(limit):.6g} deg)"
            )


def register_lens(cls):
    """Register a frozen-dataclass lens as a pytree whose fields are its leaves, as a custom node keyed by its class.

    Every family is registered with it, a new one too: `@register_lens` above `@dataclasses.dataclass(frozen=True)`.

    Not `jax.tree_util.register_dataclass`: under this JAX (0.10.2) two such classes with the same field names have
    equal tree structures (`Equidistant()` and `Stereographic()` compare equal), so a jitted function could reuse one
    lens' compilation for another whenever their hashes met in its cache. Custom nodes compare by type.
    """
    names = tuple(f.name for f in dataclasses.fields(cls))

    def flatten_with_keys(lens):
        return [(jax.tree_util.GetAttrKey(n), getattr(lens, n)) for n in names], None

    def flatten(lens):
        return [getattr(lens, n) for n in names], None

    def unflatten(_, children):
        return cls(*children)

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


@register_lens
@dataclasses.dataclass(frozen=True)
class UnifiedLens(RadialLens):
    """The unified camera model with parameter ξ (a pytree: ξ may be traced and vmapped)."""

    xi: jax.Array | float

    def radius(self, theta):
        return unified_radius(theta, self.xi)

    def angle(self, radius):
        return unified_angle(radius, self.xi)

    def radius_np(self, theta, focal=1.0):
        theta = _float_np(theta)
        return unified_radius_np(theta, np.asarray(self.xi, theta.dtype), focal)

    def angle_np(self, radius, focal=1.0):
        radius = _float_np(radius)
        return unified_angle_np(radius, np.asarray(self.xi, radius.dtype), focal)

    def max_angle(self) -> float:
        xi = float(self.params()["xi"])
        # The domain ends where cos θ + ξ = 0 (ξ <= 1); beyond ξ = 1 the curve peaks at cos θ = −1/ξ.
        return math.acos(-xi) if xi <= 1 else math.acos(-1.0 / xi)

    def max_radius(self) -> float:
        xi = float(self.params()["xi"])
        # The closed-form inverse holds for every radius up to ξ <= 1; beyond, m peaks at 1 / sqrt(ξ² − 1).
        return math.inf if xi <= 1 else 1.0 / math.sqrt(xi * xi - 1.0)

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        check_lens(self.xi, fov_deg)

    def focal_for_fov(self, fov_deg=DEFAULT_FOV_DEG, width=64.0):
        return focal_for_fov(self.xi, fov_deg, width)

    def focal_for_fov_np(self, fov_deg: float = DEFAULT_FOV_DEG, width: float = 64.0) -> float:
        return focal_for_fov_np(float(self.xi), fov_deg, width)

    def radius_ratio(self, theta: np.ndarray, theta_ref: float, *, scale: float = 1.0) -> jax.Array:
        xi = jnp.asarray(self.xi, jnp.float32)
        # sin and cos of the constant angles are taken in float64 on the host: near the rim cos θ is small, and a
        # float32 θ would cost ~1e-4 px there at ξ = 0.
        sin_t, cos_t = (jnp.asarray(f(theta), jnp.float32) for f in (np.sin, np.cos))
        sin_n, cos_n = (np.float32(f(theta_ref)) for f in (np.sin, np.cos))
        # ρ_ξ(θ) / ρ_ξ(θ_ref) with ρ_ξ(θ) = sin θ / (cos θ + ξ), in one division.
        return scale * (sin_t * (cos_n + xi)) / (sin_n * (cos_t + xi))


@register_lens
@dataclasses.dataclass(frozen=True)
class Equidistant(RadialLens):
    """The equidistant (f-θ) fisheye: r = θ."""

    def radius(self, theta):
        _check_theta(self, theta)
        return _float(theta)

    def angle(self, radius):
        _check_radius(self, radius)
        return _float(radius)

    def radius_np(self, theta, focal=1.0):
        return focal * _float_np(theta)

    def angle_np(self, radius, focal=1.0):
        return _float_np(radius) / focal


@register_lens
@dataclasses.dataclass(frozen=True)
class Equisolid(RadialLens):
    """The equisolid-angle (equal-area) fisheye: r = 2 sin(θ/2), inverse θ = 2 asin(r/2); r <= 2."""

    def radius(self, theta):
        _check_theta(self, theta)
        return 2 * jnp.sin(_float(theta) / 2)

    def angle(self, radius):
        _check_radius(self, radius)
        return 2 * jnp.arcsin(_float(radius) / 2)

    def radius_np(self, theta, focal=1.0):
        return focal * (2 * np.sin(_float_np(theta) / 2))

    def angle_np(self, radius, focal=1.0):
        return 2 * np.arcsin(np.minimum(_float_np(radius) / focal / 2, 1))


@register_lens
@dataclasses.dataclass(frozen=True)
class Stereographic(RadialLens):
    """The stereographic fisheye: r = 2 tan(θ/2), inverse θ = 2 atan(r/2) (the unified lens at ξ = 1, times 2)."""

    def radius(self, theta):
        _check_theta(self, theta)
        return 2 * jnp.tan(_float(theta) / 2)

    def angle(self, radius):
        _check_radius(self, radius)
        return 2 * jnp.arctan(_float(radius) / 2)

    def radius_np(self, theta, focal=1.0):
        return focal * (2 * np.tan(_float_np(theta) / 2))

    def angle_np(self, radius, focal=1.0):
        return 2 * np.arctan(_float_np(radius) / focal / 2)


# The Kannala-Brandt inverse: a table of r(θ) on this many angles of [0, π] brackets each root in one cell...
_KB_TABLE = 256
# ... the fold (first zero of r'(θ)) is located in its cell by this many bisection steps ...
_KB_FOLD_STEPS = 30
# ... and Newton's method, started from the linear interpolation in the cell and kept inside it, polishes the root.
_KB_NEWTON_STEPS = 6
# `check` accepts a FOV where the inverse's relative residual |θ_d(θ) − r| / r stays below this (1 float32 ulp).
_KB_RESIDUAL = 2.0**-24


def _kb_radius(theta, k1, k2, k3, k4):
    """θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸), by Horner's rule in θ² (numpy or jnp)."""
    u = theta * theta
    return theta * (1 + u * (k1 + u * (k2 + u * (k3 + u * k4))))


def _kb_slope(theta, k1, k2, k3, k4):
    """dθ_d/dθ = 1 + 3 k1 θ² + 5 k2 θ⁴ + 7 k3 θ⁶ + 9 k4 θ⁸."""
    u = theta * theta
    return 1 + u * (3 * k1 + u * (5 * k2 + u * (7 * k3 + u * (9 * k4))))


def _invert_table(radius, curve, slope, xp, end=math.pi):
    """θ in [0, fold] with curve(θ) = radius, in radius' dtype: fixed steps (numpy or jnp), for a curve rising from
    curve(0) = 0 up to its first fold (the first zero of `slope`, its derivative) or `end`, the end of its domain
    (a Python float, or an array for a traced lens). Kannala-Brandt and the polynomial families share it."""
    dtype = radius.dtype
    if isinstance(end, float):
        grid = xp.asarray(np.linspace(0.0, end, _KB_TABLE), dtype)
    else:
        end = xp.asarray(end, dtype)
        grid = xp.asarray(np.linspace(0.0, 1.0, _KB_TABLE), dtype) * end
    # The fold: the first grid angle where r' <= 0 ends the cell that holds it; bisection finds it there.
    first = xp.argmax(slope(grid) <= 0)  # 0 when r' > 0 everywhere (r'(0) = 1): no fold before the end
    hi = xp.where(first > 0, grid[first], end)
    lo = xp.where(first > 0, grid[xp.maximum(first - 1, 0)], end)
    for _ in range(_KB_FOLD_STEPS):
        mid = (lo + hi) / 2
        rising = slope(mid) > 0
        lo, hi = xp.where(rising, mid, lo), xp.where(rising, hi, mid)
    # Angles past the fold collapse onto it, so that the tabled curve is non-decreasing and its cells bracket roots.
    table_theta = xp.minimum(grid, lo)
    table_r = curve(table_theta)
    j = xp.clip(xp.searchsorted(table_r, radius, side="left"), 1, _KB_TABLE - 1)
    a, b = table_theta[j - 1], table_theta[j]
    ra, rb = table_r[j - 1], table_r[j]
    width = rb - ra
    theta = a + (b - a) * xp.where(width > 0, (radius - ra) / xp.where(width > 0, width, 1), 0)
    for _ in range(_KB_NEWTON_STEPS):
        step = (curve(theta) - radius) / slope(theta)
        theta = xp.clip(theta - xp.where(xp.isfinite(step), step, 0), a, b)
    return theta


def _kb_invert(radius, k, xp):
    """θ with θ_d(θ) = radius on the increasing branch [0, fold], in radius' dtype: fixed steps, numpy or jnp."""
    k = [xp.asarray(c, radius.dtype) for c in k]
    return _invert_table(radius, lambda t: _kb_radius(t, *k), lambda t: _kb_slope(t, *k), xp)


def _check_inverse(lens: RadialLens, fov_deg) -> None:
    """Near a fold r' is small and Newton converges slowly: verify (in float64) that the fixed steps of
    `_invert_table` reach a residual below float32 resolution over the whole FOV."""
    fov = _concrete(fov_deg)
    if lens.params() is None or fov is None:
        return
    for one in _unbatched(lens):
        theta = np.linspace(0.0, float(np.max(fov)) * math.pi / 360, 2001)
        r = one.radius_np(theta)
        exact = np.abs(one.radius_np(one.angle_np(r)) - r) <= _KB_RESIDUAL * np.maximum(r, 1e-3)
        if not np.all(exact):
            bad = theta[np.argmin(exact)]
            raise ValueError(
                f"{one!r}: the inverse is not exact at theta = {math.degrees(bad):.6g} deg, too close to the fold "
                f"at {math.degrees(one.max_angle()):.6g} deg; use a smaller field of view"
            )


@jax.custom_jvp
def _kb_angle(radius, k1, k2, k3, k4):
    """The Kannala-Brandt inverse in jnp (radius a float array; the coefficients scalars)."""
    shape = jnp.broadcast_shapes(radius.shape, *(jnp.shape(c) for c in (k1, k2, k3, k4)))
    if any(jnp.ndim(c) for c in (k1, k2, k3, k4)):
        raise ValueError("KannalaBrandt.angle takes one lens (scalar coefficients); vmap over a batch")
    theta = _kb_invert(radius.reshape(-1), (k1, k2, k3, k4), jnp)
    return theta.reshape(shape)


@_kb_angle.defjvp
def _kb_angle_jvp(primals, tangents):
    # The implicit function theorem on θ_d(θ, k) = r: dθ = (dr − Σ ∂θ_d/∂k_i dk_i) / θ_d'(θ), exact at the root
    # (differentiating through the bracketing and the Newton steps would not be).
    radius, *k = primals
    d_radius, *d_k = tangents
    theta = _kb_angle(radius, *k)
    u = theta * theta
    d_curve = theta * u * (d_k[0] + u * (d_k[1] + u * (d_k[2] + u * d_k[3])))
    return theta, (d_radius - d_curve) / _kb_slope(theta, *k)


@register_lens
@dataclasses.dataclass(frozen=True)
class KannalaBrandt(RadialLens):
    """OpenCV's fisheye model (`cv2.fisheye`, Kannala-Brandt with four coefficients): r = θ_d in focal units,
    θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸). All zero is the equidistant lens.

    The inverse brackets the root in a table of θ_d on [0, π] cut at the fold and polishes it with Newton steps
    kept inside the bracket: a fixed amount of work (jit), exact to float32, differentiable (the implicit-function
    derivative) and vmappable over a batch of coefficients.
    """

    k1: jax.Array | float = 0.0
    k2: jax.Array | float = 0.0
    k3: jax.Array | float = 0.0
    k4: jax.Array | float = 0.0

    @classmethod
    def from_coeffs(cls, coeffs) -> KannalaBrandt:
        """From OpenCV's D: shape (4,), (4, 1) or (1, 4) for one lens, (B, 4) for a batch."""
        d = np.asarray(coeffs, np.float64)
        if d.shape in ((4, 1), (1, 4)):
            d = d.reshape(4)
        if d.ndim not in (1, 2) or d.shape[-1] != 4:
            pinhole = d.size in (5, 8, 12, 14)  # the lengths of OpenCV's pinhole (cv2.calibrateCamera) distortion
            raise ValueError(
                f"Kannala-Brandt coefficients must have shape (4,), (4, 1), (1, 4) or (B, 4) (k1..k4), got {d.shape}"
                + ("; that many belong to OpenCV's pinhole model, not cv2.fisheye" if pinhole else "")
            )
        return cls(*(d[..., i] if d.ndim == 2 else float(d[i]) for i in range(4)))

    def coeffs(self):
        return (self.k1, self.k2, self.k3, self.k4)

    def radius(self, theta):
        _check_theta(self, theta)
        return _kb_radius(_float(theta), *self.coeffs())

    def angle(self, radius):
        _check_radius(self, radius)
        radius = _float(radius)
        return _kb_angle(radius, *(jnp.asarray(c, radius.dtype) for c in self.coeffs()))

    def radius_np(self, theta, focal=1.0):
        theta = _float_np(theta)
        return focal * _kb_radius(theta, *(np.asarray(c, theta.dtype) for c in self.coeffs()))

    def angle_np(self, radius, focal=1.0):
        radius = _float_np(radius) / focal
        return _kb_invert(radius.reshape(-1), self.coeffs(), np).reshape(radius.shape)

    def max_angle(self) -> float:
        k = self.params()
        # r'(θ) is a quartic in u = θ²; its smallest positive real root is the first fold.
        roots = np.roots([9 * k["k4"], 7 * k["k3"], 5 * k["k2"], 3 * k["k1"], 1.0])
        real = roots.real[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))]
        real = real[real > 0]
        return min(math.pi, math.sqrt(float(real.min()))) if real.size else math.pi

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().check(fov_deg)
        _check_inverse(self, fov_deg)


# The unified lens with a radial polynomial (the radial part of the MEI model of camodocal and KITTI-360): with
# m = sin θ / (cos θ + ξ), r = m (1 + k1 m² + k2 m⁴). Its inverse stays this far (in cos θ) inside the end of the
# unified domain cos θ = −ξ (ξ <= 1), where r is infinite and a table could not hold it.
_UP_DOMAIN_MARGIN = 1e-5


def _up_radius(theta, xi, k1, k2, xp):
    """r = m (1 + k1 m² + k2 m⁴) with m = sin θ / (cos θ + ξ) (numpy or jnp)."""
    m = xp.sin(theta) / (xp.cos(theta) + xi)
    u = m * m
    return m * (1 + u * (k1 + u * k2))


def _up_slope(theta, xi, k1, k2, xp):
    """dr/dθ = (1 + 3 k1 m² + 5 k2 m⁴) · dm/dθ, dm/dθ = (1 + ξ cos θ) / (cos θ + ξ)²."""
    c = xp.cos(theta)
    m = xp.sin(theta) / (c + xi)
    u = m * m
    return (1 + u * (3 * k1 + u * (5 * k2))) * (1 + xi * c) / ((c + xi) * (c + xi))


def _up_end(xi, xp):
    """The last angle the inverse tables: just inside cos θ = −ξ for ξ < 1, just short of π otherwise (where a
    ξ > 1 lens has folded long before)."""
    return xp.arccos(xp.maximum(-xi, -1.0) + _UP_DOMAIN_MARGIN)


def _up_invert(radius, xi, k1, k2, xp):
    xi, k1, k2 = (xp.asarray(c, radius.dtype) for c in (xi, k1, k2))
    return _invert_table(
        radius,
        lambda t: _up_radius(t, xi, k1, k2, xp),
        lambda t: _up_slope(t, xi, k1, k2, xp),
        xp,
        end=_up_end(xi, xp),
    )


@jax.custom_jvp
def _up_angle(radius, xi, k1, k2):
    """The unified-polynomial inverse in jnp (radius a float array; the parameters scalars)."""
    if any(jnp.ndim(c) for c in (xi, k1, k2)):
        raise ValueError("UnifiedPolynomial.angle takes one lens (scalar parameters); vmap over a batch")
    return _up_invert(radius.reshape(-1), xi, k1, k2, jnp).reshape(radius.shape)


@_up_angle.defjvp
def _up_angle_jvp(primals, tangents):
    # The implicit function theorem on r(θ; ξ, k1, k2) = radius, as for Kannala-Brandt: ∂r/∂ξ = −P'(m) m / (cos θ + ξ)
    # with P(m) = m (1 + k1 m² + k2 m⁴), ∂r/∂k1 = m³, ∂r/∂k2 = m⁵.
    radius, xi, k1, k2 = primals
    d_radius, d_xi, d_k1, d_k2 = tangents
    theta = _up_angle(radius, xi, k1, k2)
    c = jnp.cos(theta)
    m = jnp.sin(theta) / (c + xi)
    u = m * m
    d_poly = 1 + u * (3 * k1 + u * (5 * k2))
    d_curve = -d_poly * m / (c + xi) * d_xi + m * u * (d_k1 + u * d_k2)
    return theta, (d_radius - d_curve) / _up_slope(theta, xi, k1, k2, jnp)


@register_lens
@dataclasses.dataclass(frozen=True)
class UnifiedPolynomial(RadialLens):
    """The unified lens with a radial polynomial, the radial part of the MEI model (camodocal, KITTI-360 fisheyes):
    r = m (1 + k1 m² + k2 m⁴), m = sin θ / (cos θ + ξ), in units of the focal length (MEI's γ). k1 = k2 = 0 is
    `UnifiedLens(ξ)`. Any ξ >= 0: for ξ > 1 (KITTI-360: 2.2 and 2.6) m folds at cos θ = −1/ξ, and negative k1, k2
    can fold the curve earlier, where dr/dm = 1 + 3 k1 m² + 5 k2 m⁴ reaches 0.

    The inverse is Kannala-Brandt's (bracketed Newton on a table cut at the fold), differentiable through the
    implicit function (`jax.custom_jvp`), jit-able and vmappable over a batch of parameters.
    """

    xi: jax.Array | float = 0.0
    k1: jax.Array | float = 0.0
    k2: jax.Array | float = 0.0

    def params(self) -> dict[str, np.ndarray] | None:
        values = _lens_params(self)
        if values is not None and np.any(values["xi"] < 0):
            raise ValueError(f"UnifiedPolynomial parameter xi must be >= 0, got {values['xi']!r}")
        return values

    def radius(self, theta):
        _check_theta(self, theta)
        theta = _float(theta)
        th, xi = _concrete(theta), _concrete(self.xi)
        if th is not None and xi is not None and np.any(np.cos(th) + xi <= 0):
            raise ValueError(
                f"incidence angle {float(np.max(th)):.6g} rad is outside the unified lens' domain at xi="
                f"{float(np.min(xi)):g} (needs cos(theta) + xi > 0)"
            )
        return _up_radius(theta, *(jnp.asarray(c, theta.dtype) for c in (self.xi, self.k1, self.k2)), jnp)

    def angle(self, radius):
        _check_radius(self, radius)
        radius = _float(radius)
        return _up_angle(radius, *(jnp.asarray(c, radius.dtype) for c in (self.xi, self.k1, self.k2)))

    def radius_np(self, theta, focal=1.0):
        theta = _float_np(theta)
        return focal * _up_radius(theta, *(np.asarray(c, theta.dtype) for c in (self.xi, self.k1, self.k2)), np)

    def angle_np(self, radius, focal=1.0):
        radius = _float_np(radius) / focal
        return _up_invert(radius.reshape(-1), self.xi, self.k1, self.k2, np).reshape(radius.shape)

    def plane_radius_np(self, theta):
        """m = sin θ / (cos θ + ξ), the radius on MEI's normalised plane before the polynomial (numpy)."""
        theta = _float_np(theta)
        return np.sin(theta) / (np.cos(theta) + np.asarray(self.xi, theta.dtype))

    def _plane_limits(self) -> tuple[float, float, bool]:
        """(θ, m) where the curve stops increasing, and whether that is the domain end (r → ∞) rather than a fold."""
        p = self.params()
        xi, k1, k2 = (float(p[k]) for k in ("xi", "k1", "k2"))
        # The domain ends at cos θ = −ξ (ξ <= 1, r → ∞ there); for ξ > 1, m(θ) peaks at cos θ = −1/ξ.
        theta = math.acos(-xi) if xi <= 1 else math.acos(-1.0 / xi)
        m_end = math.inf if xi <= 1 else 1.0 / math.sqrt(xi * xi - 1.0)
        # dr/dm = 1 + 3 k1 u + 5 k2 u², u = m²: its smallest positive root folds the curve where m reaches it.
        roots = np.roots([5 * k2, 3 * k1, 1.0])
        real = roots.real[(np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots))) & (roots.real > 0)]
        if real.size and math.sqrt(float(real.min())) < m_end:
            m_fold = math.sqrt(float(real.min()))
            return float(unified_angle_np(m_fold, xi)), m_fold, False
        return min(theta, math.pi), m_end, xi <= 1

    def max_angle(self) -> float:
        return self._plane_limits()[0]

    def _last_angle(self) -> float:
        """The last angle the inverse reaches: the fold, or just inside the end of the domain (`_up_end`)."""
        theta, _, domain_end = self._plane_limits()
        return float(_up_end(np.float64(self.params()["xi"]), np)) if domain_end else theta

    def max_plane_radius(self) -> float:
        """m at the last angle the inverse reaches (the fold, or just inside the end of the domain, where m is
        ~1e5 and more): the largest plane radius with a unique ray."""
        return float(self.plane_radius_np(np.float64(self._last_angle())))

    def max_radius(self) -> float:
        return float(self.radius_np(np.float64(self._last_angle())))

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().check(fov_deg)
        _check_inverse(self, fov_deg)


# WoodScape's radial_poly in units of its first coefficient (the focal length f = k1 px / rad):
# r = θ + a2 θ² + a3 θ³ + a4 θ⁴ with a_i = k_i / k1.


def _tp_radius(theta, a2, a3, a4):
    """r = θ (1 + a2 θ + a3 θ² + a4 θ³), by Horner's rule (numpy or jnp)."""
    return theta * (1 + theta * (a2 + theta * (a3 + theta * a4)))


def _tp_slope(theta, a2, a3, a4):
    """dr/dθ = 1 + 2 a2 θ + 3 a3 θ² + 4 a4 θ³."""
    return 1 + theta * (2 * a2 + theta * (3 * a3 + theta * (4 * a4)))


def _tp_invert(radius, a, xp):
    a = [xp.asarray(c, radius.dtype) for c in a]
    return _invert_table(radius, lambda t: _tp_radius(t, *a), lambda t: _tp_slope(t, *a), xp)


@jax.custom_jvp
def _tp_angle(radius, a2, a3, a4):
    """The θ-polynomial inverse in jnp (radius a float array; the coefficients scalars)."""
    if any(jnp.ndim(c) for c in (a2, a3, a4)):
        raise ValueError("ThetaPolynomial.angle takes one lens (scalar coefficients); vmap over a batch")
    return _tp_invert(radius.reshape(-1), (a2, a3, a4), jnp).reshape(radius.shape)


@_tp_angle.defjvp
def _tp_angle_jvp(primals, tangents):
    # The implicit function theorem: ∂r/∂a_i = θ^i.
    radius, *a = primals
    d_radius, *d_a = tangents
    theta = _tp_angle(radius, *a)
    d_curve = theta * theta * (d_a[0] + theta * (d_a[1] + theta * d_a[2]))
    return theta, (d_radius - d_curve) / _tp_slope(theta, *a)


@register_lens
@dataclasses.dataclass(frozen=True)
class ThetaPolynomial(RadialLens):
    """A polynomial in θ, WoodScape's `radial_poly` normalised by its first coefficient: ρ = k1 θ + k2 θ² + k3 θ³ +
    k4 θ⁴ px is f · r(θ) with f = k1 and r = θ + a2 θ² + a3 θ³ + a4 θ⁴, a_i = k_i / k1 (`from_woodscape`). All zero
    is the equidistant lens. Its inverse, derivatives and checks are Kannala-Brandt's.
    """

    a2: jax.Array | float = 0.0
    a3: jax.Array | float = 0.0
    a4: jax.Array | float = 0.0

    @classmethod
    def from_woodscape(cls, k1: float, k2: float, k3: float, k4: float) -> tuple[ThetaPolynomial, float]:
        """WoodScape's k1..k4 (px) → (the lens, its focal length k1 px). k1 must be > 0."""
        if not (math.isfinite(k1) and k1 > 0):
            raise ValueError(f"WoodScape's k1 (the focal length, px / rad) must be finite and > 0, got {k1!r}")
        return cls(k2 / k1, k3 / k1, k4 / k1), float(k1)

    def coeffs(self):
        return (self.a2, self.a3, self.a4)

    def radius(self, theta):
        _check_theta(self, theta)
        theta = _float(theta)
        return _tp_radius(theta, *(jnp.asarray(c, theta.dtype) for c in self.coeffs()))

    def angle(self, radius):
        _check_radius(self, radius)
        radius = _float(radius)
        return _tp_angle(radius, *(jnp.asarray(c, radius.dtype) for c in self.coeffs()))

    def radius_np(self, theta, focal=1.0):
        theta = _float_np(theta)
        return focal * _tp_radius(theta, *(np.asarray(c, theta.dtype) for c in self.coeffs()))

    def angle_np(self, radius, focal=1.0):
        radius = _float_np(radius) / focal
        return _tp_invert(radius.reshape(-1), self.coeffs(), np).reshape(radius.shape)

    def max_angle(self) -> float:
        a = self.params()
        # r'(θ) is a cubic; its smallest positive real root is the first fold.
        roots = np.roots([4 * a["a4"], 3 * a["a3"], 2 * a["a2"], 1.0])
        real = roots.real[(np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots))) & (roots.real > 0)]
        return min(math.pi, float(real.min())) if real.size else math.pi

    def check(self, fov_deg=DEFAULT_FOV_DEG) -> None:
        super().check(fov_deg)
        _check_inverse(self, fov_deg)


def as_lens(lens) -> RadialLens:
    """A RadialLens as it is; a number or array ξ as `UnifiedLens(ξ)` (unchanged, so results stay bit-identical)."""
    if isinstance(lens, RadialLens):
        return lens
    if isinstance(lens, (bool, str, bytes)) or lens is None:
        raise TypeError(f"a lens is a RadialLens or the unified model's xi (a number), got {lens!r}")
    return UnifiedLens(lens)


def lens_shape(lens) -> tuple[int, ...]:
    """The batch shape of a lens (() for one lens); ξ for a number or array."""
    lens = as_lens(lens)
    shapes = {np.shape(getattr(lens, f.name)) for f in dataclasses.fields(lens)}
    if len(shapes) > 1:
        lens.params()  # the clear error when concrete
        raise ValueError(f"{type(lens).__name__} parameters must share one shape, got {sorted(shapes)}")
    return shapes.pop() if shapes else ()


def host_lens(lens) -> RadialLens:
    """`as_lens(lens)` with concrete Python-float fields (hashable), for host code; one lens only."""
    lens = as_lens(lens)
    if lens.params() is None:
        raise ValueError(f"host code needs a concrete lens, got traced parameters in {type(lens).__name__}")
    if lens_shape(lens) != ():
        raise ValueError(f"host code takes one lens, got a batch of shape {lens_shape(lens)}")
    return next(_unbatched(lens))


def unstack_lenses(lens) -> list[RadialLens]:
    """A concrete lens batch (fields of shape (n,)) → its n single lenses with Python-float fields (`stack_lenses`
    undone); a lens without parameters → [that lens]."""
    return list(_unbatched(as_lens(lens)))


def stack_lenses(lenses) -> RadialLens:
    """Lenses of one family (a sequence) → one batch with float32 fields of shape (n,); a family without
    parameters (`Equidistant()`, ...) stays its one lens, which serves every image."""
    first = lenses[0]
    names = [f.name for f in dataclasses.fields(first)]
    if not names:
        return first
    return type(first)(**{k: np.array([getattr(x, k) for x in lenses], np.float32) for k in names})


def max_angle(fov_deg=DEFAULT_FOV_DEG) -> float:
    """θ_max = FOV/2 in rad, for a concrete FOV."""
    fov = float(fov_deg)
    if not 0 < fov < 360:
        raise ValueError(f"field of view must lie in (0, 360) degrees, got {fov}")
    return math.radians(fov) / 2
