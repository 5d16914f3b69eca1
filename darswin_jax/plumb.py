"""Plumb-line evidence for a fisheye's lens: how well the image's edges fit straight lines in the world under each
candidate unified lens, and the ring statistics of its edge orientations.

A straight line in the world is a great circle of the viewing sphere, which a radial lens draws as a curve whose
bend at each image point follows from the lens. For every strong edge pixel (position p, edge direction t, the
isophote's measured curvature κ in px⁻¹) and a candidate ξ, `edge_curvature_cost` unprojects p and a step along t,
follows the great circle through them and projects it back: κ̂(ξ) is the curvature that edge would have if it were
a straight line seen through ξ. The cost at ξ is the weighted mean of min((κ − κ̂(ξ))², τ²): pixels on straight
edges agree at the true lens, every other pixel adds the same capped amount to every candidate. The residual lives
in image pixels, so the noise of κ is the same for every candidate (a residual on the sphere favours lenses that
squeeze the image's periphery into a few degrees). Radial edges are straight under every lens and carry nothing.

`ring_orientation` gives, per ring of the image, how radial the edge orientations are: a lens that stretches the
periphery radially (ξ < 1) turns the gradients there tangential, one that compresses it (ξ > 1) radial.

Image convention of the fisheyes here (docs/data.md): pixel (row, col) of an S-px image at u = col, v = row on
linspace(−1, 1, S), the FOV circle r <= 1 at θ_max = fov/2. Pure jax.numpy: jit, vmap and grad pass through (the
estimator stops the gradient at these features). Docs: docs/lenses.md#without-a-calibration-the-lens-estimator.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "EdgeElements",
    "edge_curvature_cost",
    "edge_elements",
    "gaussian_blur",
    "gaussian_derivatives",
    "ring_orientation",
    "straight_curvature",
]


def _kernels(sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sampled Gaussian smoothing, first- and second-derivative correlation kernels (truncated at 3 σ + 1),
    normalised so that they are exact on constants, ramps and parabolas: Σ k0 = 1, Σ u k1 = 1, Σ k2 = 0,
    Σ u²/2 k2 = 1."""
    half = max(1, int(math.ceil(3.0 * sigma)) + 1)
    u = np.arange(-half, half + 1, dtype=np.float64)
    g = np.exp(-0.5 * (u / sigma) ** 2)
    k0 = g / g.sum()
    k1 = u * g
    k1 /= np.sum(u * k1)
    k2 = (u * u - np.sum(u * u * g) / g.sum()) * g
    k2 /= np.sum(u * u / 2 * k2)
    return k0.astype(np.float32), k1.astype(np.float32), k2.astype(np.float32)


def _correlate(x: jax.Array, k: np.ndarray, axis: int) -> jax.Array:
    """Σ_u k[u] x[i + u] along axis (zeros outside the image)."""
    half = (k.shape[0] - 1) // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (half, half)
    xp = jnp.pad(x, pad)
    n = x.shape[axis]
    return sum(float(k[j]) * jax.lax.slice_in_dim(xp, j, j + n, axis=axis) for j in range(k.shape[0]))


def gaussian_blur(gray: jax.Array, sigma: float) -> jax.Array:
    """(..., S, S) images blurred by a separable Gaussian of `sigma` px (zero outside the image)."""
    k0 = _kernels(float(sigma))[0]
    x = jnp.asarray(gray, jnp.float32)
    return _correlate(_correlate(x, k0, -1), k0, -2)


def gaussian_derivatives(gray: jax.Array, sigma: float) -> tuple[jax.Array, ...]:
    """(Ix, Iy, Ixx, Ixy, Iyy) per pixel of (..., S, S) images at scale `sigma` px (Gaussian derivative filters; x
    along columns, y along rows). One consistent set of filters: finite differences of a blurred image (a 4-px
    stencil for the second derivatives) read the isophotes of a sharp edge 5-10 % straighter than they are."""
    k0, k1, k2 = _kernels(float(sigma))
    x = jnp.asarray(gray, jnp.float32)
    rows0, rows1, rows2 = (_correlate(x, k, -2) for k in (k0, k1, k2))  # along y
    ix, ixx, ixy = _correlate(rows0, k1, -1), _correlate(rows0, k2, -1), _correlate(rows1, k1, -1)
    iy, iyy = _correlate(rows1, k0, -1), _correlate(rows2, k0, -1)
    return ix, iy, ixx, ixy, iyy


class EdgeElements(dict):
    """The strongest edge pixels of an image: x, y (image coordinates on linspace(−1, 1, S)), tx, ty (unit edge
    direction), nx, ny (unit gradient direction), kappa (isophote curvature along n, px⁻¹), weight (gradient
    magnitude; 0 for slots beyond the pixels inside the circle) and size S; each (count,)."""


def edge_elements(gray: jax.Array, *, sigma: float = 1.5, count: int = 2048, margin_px: float | None = None) -> dict:
    """The `count` pixels of largest gradient magnitude inside the FOV circle (less `margin_px`, default 3 σ + 4, so
    that the rim's own edge stays out) of one (S, S) image blurred by `sigma`, with their edge geometry
    (`EdgeElements`). The isophote curvature is κ = −(Iy² Ixx − 2 Ix Iy Ixy + Ix² Iyy) / |∇I|³: the level curve
    through p is p + s t + ½ s² κ n to second order, t = (−Iy, Ix) / |∇I|, n = ∇I / |∇I|."""
    gray = jnp.asarray(gray, jnp.float32)
    if gray.ndim != 2 or gray.shape[0] != gray.shape[1]:
        raise ValueError(f"edge_elements: gray must be a square (S, S) image, got {tuple(gray.shape)}")
    size = gray.shape[0]
    margin = 3.0 * sigma + 4.0 if margin_px is None else float(margin_px)
    ix, iy, ixx, ixy, iyy = gaussian_derivatives(gray, sigma)
    t = jnp.linspace(-1.0, 1.0, size)
    x, y = jnp.meshgrid(t, t)
    inside = jnp.hypot(x, y) < 1.0 - margin * 2.0 / size
    mag = jnp.hypot(ix, iy)
    score = jnp.where(inside, mag, -1.0).ravel()
    _, idx = jax.lax.top_k(score, min(int(count), size * size))
    flat = lambda a: a.ravel()[idx]  # noqa: E731
    gx, gy, m = flat(ix), flat(iy), flat(mag)
    valid = flat(inside) & (m > 1e-6)
    safe = jnp.where(valid, m, 1.0)
    kappa = -(gy**2 * flat(ixx) - 2.0 * gx * gy * flat(ixy) + gx**2 * flat(iyy)) / safe**3
    return EdgeElements(
        x=flat(x), y=flat(y), tx=-gy / safe, ty=gx / safe, nx=gx / safe, ny=gy / safe,
        kappa=jnp.where(valid, kappa, 0.0), weight=jnp.where(valid, m, 0.0), size=size,
    )  # fmt: skip


def _unified_rays(x, y, xi, rmax):
    """Unit rays (..., 3) of image points through the unified lens ξ whose rim r = 1 is at focal radius rmax: the
    lens' own inverse, η = (ξ + √(1 + (1 − ξ²) m²)) / (1 + m²), ray = (η m_x, η m_y, η − ξ) (no trigonometry)."""
    mx, my = x * rmax, y * rmax
    m2 = mx * mx + my * my
    eta = (xi + jnp.sqrt(jnp.maximum(1.0 + (1.0 - xi * xi) * m2, 0.0))) / (1.0 + m2)
    return jnp.stack([eta * mx, eta * my, eta - xi], axis=-1)


def _unified_project(d, xi, rmax):
    """Image points of unit rays (..., 3): m = (d_x, d_y) / (d_z + ξ), over the rim's focal radius."""
    scale = 1.0 / ((d[..., 2] + xi) * rmax)
    return d[..., 0] * scale, d[..., 1] * scale


def straight_curvature(edges: dict, xi, *, fov_deg: float, step_px: float = 2.0) -> jax.Array:
    """κ̂ (count,) px⁻¹: the curvature along n that each edge element would have if it were a straight line in the
    world seen through the unified lens ξ (a great circle through its ray, tangent to its edge direction)."""
    half = math.radians(fov_deg) / 2.0
    rmax = math.sin(half) / (math.cos(half) + xi)
    px = 2.0 / edges["size"]  # one pixel in image coordinates
    x, y = edges["x"], edges["y"]
    d0 = _unified_rays(x, y, xi, rmax)
    dt = _unified_rays(x + px * step_px * edges["tx"], y + px * step_px * edges["ty"], xi, rmax)
    u = dt - jnp.sum(dt * d0, axis=-1, keepdims=True) * d0
    sin_a = jnp.linalg.norm(u, axis=-1, keepdims=True)
    u = u / jnp.maximum(sin_a, 1e-12)
    cos_a = jnp.sqrt(jnp.clip(1.0 - sin_a * sin_a, 0.0, 1.0))
    ax, ay = _unified_project(cos_a * d0 + sin_a * u, xi, rmax)
    bx, by = _unified_project(cos_a * d0 - sin_a * u, xi, rmax)
    offset = (((ax + bx) / 2 - x) * edges["nx"] + ((ay + by) / 2 - y) * edges["ny"]) / px  # chord midpoint, px
    half_chord2 = ((ax - bx) ** 2 + (ay - by) ** 2) / 4.0 / px**2
    return 2.0 * offset / jnp.maximum(half_chord2, 1e-12)


def edge_curvature_cost(edges: dict, candidates, *, fov_deg: float, tau: float = 0.006,
                        step_px: float = 2.0) -> jax.Array:  # fmt: skip
    """The plumb-line cost (C,) of each candidate ξ: Σ w min((κ − κ̂(ξ))², τ²) / (τ² Σ w), in [0, 1] (1 when no
    edge fits a straight line at ξ; 0 for an image with no edge pixel)."""
    candidates = jnp.asarray(candidates, jnp.float32)
    w = edges["weight"]

    def one(xi):
        r = edges["kappa"] - straight_curvature(edges, xi, fov_deg=fov_deg, step_px=step_px)
        return jnp.sum(w * jnp.minimum(r * r, tau * tau)) / (tau * tau)

    return jax.vmap(one)(candidates) / jnp.maximum(jnp.sum(w), 1e-12)


def ring_orientation(gray: jax.Array, *, sigma: float, rings: int, margin_px: float | None = None) -> jax.Array:
    """Per ring of the FOV circle (`rings` equal steps of radius up to the margin, default 3 σ + 2 px): the
    √|∇I|-weighted mean of cos 2α (α: the gradient's angle to the radial direction; 1 all radial, −1 all
    tangential), the weighted |mean sin 2α|, and ln of the mean gradient magnitude, of one (S, S) image blurred by
    `sigma` → (3 · rings,)."""
    gray = jnp.asarray(gray, jnp.float32)
    size = gray.shape[-1]
    margin = 3.0 * sigma + 2.0 if margin_px is None else float(margin_px)
    ix, iy = gaussian_derivatives(gray, sigma)[:2]
    t = np.linspace(-1.0, 1.0, size)
    x, y = np.meshgrid(t, t)
    r = np.hypot(x, y)
    lim = 1.0 - margin * 2.0 / size
    ring = np.clip((r / lim * rings).astype(np.int64), 0, rings - 1)
    member = (ring[..., None] == np.arange(rings)) & (r < lim)[..., None]  # (S, S, rings)
    member = jnp.asarray(member, jnp.float32)
    ux, uy = jnp.asarray(x / np.maximum(r, 1e-9)), jnp.asarray(y / np.maximum(r, 1e-9))
    gr, gt = ix * ux + iy * uy, -ix * uy + iy * ux
    e = gr * gr + gt * gt + 1e-12
    m = jnp.sqrt(e)
    w = jnp.sqrt(m)
    pool = lambda a: jnp.einsum("ij,ijk->k", a, member)  # noqa: E731
    den = pool(w) + 1e-9
    cos2 = pool(w * (gr * gr - gt * gt) / e) / den
    sin2 = jnp.abs(pool(w * 2.0 * gr * gt / e)) / den
    energy = jnp.log(pool(m) / (jnp.sum(member, axis=(0, 1)) + 1e-9) + 1e-5)
    return jnp.concatenate([cos2, sin2, energy])
