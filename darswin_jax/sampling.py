"""Where DarSwin-Unet samples the image: g(θ), ring angles, ring radii and the polar sample grid
(docs/reference.md#ring-angles, #sample-grid).

The ring angles θ_i are a constant of the model (they depend on the spacing and the FOV, never on the lens or the
image), so they are computed once on the host. Everything that depends on the lens (ring radii, the grid, the gathered
polar image) is pure: jit-able, with the lens traced, and mapped over a batch of lenses with `jax.vmap`. A lens is the
unified model's ξ (a number) or any `lens.RadialLens`. All of it is jnp code; the compiled CPU kernel of
`darswin_jax.native` runs only when `sample_polar` is asked for it (`impl="native"`, or DARSWIN_NATIVE=1).

Run `python -m darswin_jax.sampling search` for the paper's exhaustive search of the g constants.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import math
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import backend, gather, native
from darswin_jax.lens import DEFAULT_FOV_DEG, as_lens, max_angle, unified_radius_np

SPACINGS = ("g", "theta", "tan")
INVERSES = ("reference", "exact")
# The published model's g look-up table has 10,000 entries on [0, θ_max] (docs/reference.md#ring-angles).
_G_TABLE_SIZE = 10_000


class GParams(NamedTuple):
    """Constants of g(θ) = λ·b·(θ/a)^n + (1 − λ)·(1 − (1 − θ/a)^m), a = θ_max (paper eq. 7)."""

    lam: float
    m: float
    n: float
    b: float


# The constants of the authors' released code, which produced the published checkpoints (docs/reference.md#ring-angles).
G_PUBLISHED = GParams(lam=1 / 3, m=2.288135593220339, n=5.0, b=8.31578947368421)
# The constants printed in the paper's text (sec. 3.2); they score worse on the paper's own objective.
G_PAPER = GParams(lam=0.777, m=5.5084, n=5.0, b=4.1052)
G_PARAMS = {"published": G_PUBLISHED, "paper": G_PAPER}


def _resolve_params(params: GParams | str) -> GParams:
    if isinstance(params, str):
        if params not in G_PARAMS:
            raise ValueError(f"unknown g constant set {params!r}; choose one of {sorted(G_PARAMS)} or pass GParams")
        return G_PARAMS[params]
    return GParams(*params)


def g_function(theta, params: GParams | str = G_PUBLISHED, *, theta_max: float):
    """g(θ) for θ in [0, theta_max] (rad); works on numpy and jnp arrays alike."""
    lam, m, n, b = _resolve_params(params)
    x = theta / theta_max
    return lam * b * x**n + (1 - lam) * (1 - (1 - x) ** m)


def _check_counts(**counts: int) -> None:
    for name, value in counts.items():
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


def _torch_linspace_f32(start: float, end: float, steps: int) -> np.ndarray:
    """float32 linspace rounded exactly as the published code's (PyTorch's CPU kernel) rounds it.

    PyTorch fills the first half as start + i·step and the second half as end − (steps − 1 − i)·step, with a float32
    step and one fused multiply-add (a single rounding). numpy emulates the FMA exactly in float64: the product of two
    float32 numbers and its sum with a float32 are exact there. Matching this is what makes the floor look-up pick
    the same table entries as the published model (verified bit for bit on tests/golden/rings.npz).
    """
    f32 = np.float32
    i = np.arange(steps, dtype=np.float64)
    step = np.float64((f32(end) - f32(start)) / f32(max(steps - 1, 1)))
    head = np.float64(f32(start)) + i * step
    tail = np.float64(f32(end)) - (steps - 1 - i) * step
    return np.where(i < steps // 2, head, tail).astype(np.float32)


@functools.lru_cache(maxsize=64)
def _ring_angles_np(spacing: str, num_rings: int, fov_deg: float, inverse: str, params: GParams) -> np.ndarray:
    theta_max = max_angle(fov_deg)
    # "theta" and "tan": evenly spaced, both ends included; the published code forms the quotient i/(N-1) in float32.
    quotient = (np.arange(num_rings, dtype=np.float32) / np.float32(max(num_rings - 1, 1))).astype(np.float64)
    if spacing == "theta":
        return quotient * theta_max
    if spacing == "tan":
        if fov_deg >= 180:
            raise ValueError(f"the 'tan' spacing needs a field of view below 180 deg, got {fov_deg}")
        return np.arctan(quotient * math.tan(theta_max))
    # "g": ring targets uniform in g, y_i = i·G/N for i < N (the endpoint G is not a ring).
    big_g = float(g_function(theta_max, params, theta_max=theta_max))
    targets = _torch_linspace_f32(0.0, big_g, num_rings + 1)[:num_rings].astype(np.float64)
    if inverse == "reference":
        # The published floor look-up: the largest table entry t_j with g(t_j) <= y_i. Its last float32 entry can
        # exceed θ_max by rounding, where g is undefined: such entries can never be chosen.
        table = _torch_linspace_f32(0.0, theta_max, _G_TABLE_SIZE).astype(np.float64)
        with np.errstate(invalid="ignore"):
            g_table = g_function(np.minimum(table, theta_max), params, theta_max=theta_max)
        g_table = np.where(table > theta_max, np.inf, g_table)
        if np.any(np.diff(g_table) < 0):
            raise ValueError(f"g constants {params} do not give a monotone g on [0, theta_max]")
        idx = np.searchsorted(g_table, targets, side="right") - 1
        return table[idx]
    # Exact inverse by bisection in float64 (g is strictly increasing on [0, θ_max]).
    lo = np.zeros_like(targets)
    hi = np.full_like(targets, theta_max)
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        below = g_function(mid, params, theta_max=theta_max) <= targets
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _validate_spacing(spacing: str, inverse: str) -> None:
    if spacing not in SPACINGS:
        raise ValueError(f"unknown spacing {spacing!r}; choose one of {SPACINGS}")
    if inverse not in INVERSES:
        raise ValueError(f"unknown g inverse {inverse!r}; choose one of {INVERSES}")


def ring_angles_np(
    spacing: str = "g",
    *,
    num_rings: int = 400,
    fov_deg: float = DEFAULT_FOV_DEG,
    inverse: str = "reference",
    params: GParams | str = G_PUBLISHED,
) -> np.ndarray:
    """`ring_angles` as a float64 numpy array (host side)."""
    _validate_spacing(spacing, inverse)
    _check_counts(num_rings=num_rings)
    max_angle(fov_deg)  # validates the FOV
    return _ring_angles_np(spacing, int(num_rings), float(fov_deg), inverse, _resolve_params(params)).copy()


def ring_angles(
    spacing: str = "g",
    *,
    num_rings: int = 400,
    fov_deg: float = DEFAULT_FOV_DEG,
    inverse: str = "reference",
    params: GParams | str = G_PUBLISHED,
) -> jax.Array:
    """Incidence angles θ_i (rad) of the sample rings, shape (num_rings,).

    spacing: "g" (the published model: uniform in g(θ)), "theta" (uniform in θ) or "tan" (uniform in tan θ).
    inverse: for "g", "reference" reproduces the published float32 floor look-up (default); "exact" inverts g exactly.
    params: the g constants (G_PUBLISHED by default, "paper" for the paper's printed set, or any GParams).
    """
    return jnp.asarray(ring_angles_np(spacing, num_rings=num_rings, fov_deg=fov_deg, inverse=inverse, params=params))


def ring_radii(
    lens,
    *,
    spacing: str = "g",
    num_rings: int = 400,
    fov_deg: float = DEFAULT_FOV_DEG,
    image_size: int = 64,
    inverse: str = "reference",
    params: GParams | str = G_PUBLISHED,
) -> jax.Array:
    """Ring radii r_i in px of a lens, shape (num_rings,): ring 0 at 0, the outermost at image_size / 2.

    `xi`: the unified lens' ξ (a number) or any `lens.RadialLens` (one lens; vmap over a batch).
    r_i = R · ρ(θ_i) / ρ(θ_norm), ρ the lens curve (ρ_ξ(θ) = sin θ / (cos θ + ξ) for the unified lens),
    R = image_size / 2. As published, the g spacing normalises by its last ring θ_{N−1} (not θ_max); "theta" and
    "tan" normalise by θ_max.
    """
    curve = as_lens(lens)
    curve.check(fov_deg)
    _check_counts(image_size=image_size)
    theta = ring_angles_np(spacing, num_rings=num_rings, fov_deg=fov_deg, inverse=inverse, params=params)
    theta_norm = theta[-1] if spacing == "g" else max_angle(fov_deg)
    return curve.radius_ratio(theta, theta_norm, scale=image_size / 2)


def azimuths(num_azimuths: int = 256) -> np.ndarray:
    """Sample azimuths φ_k = 2πk/N (rad), k = 0..N−1; φ = 0 points down the image, φ = 90° to the right."""
    _check_counts(num_azimuths=num_azimuths)
    return 2 * np.pi * np.arange(num_azimuths) / num_azimuths


def azimuth_table(num_azimuths: int = 256) -> np.ndarray:
    """(N_φ, 2) float32 (cos φ_k, sin φ_k): the factors `polar_grid` multiplies the ring radii by."""
    phi = azimuths(num_azimuths)
    return np.stack([np.cos(phi), np.sin(phi)], axis=-1).astype(np.float32)


def grid_sizes(radius_cuts: int, azimuth_cuts: int, samples_per_patch) -> tuple[int, int]:
    """(num_rings, num_azimuths) of a polar grid: cuts times samples per patch on each axis, validated."""
    if len(tuple(samples_per_patch)) != 2:
        raise ValueError(f"samples_per_patch must be (radial, azimuthal), got {samples_per_patch!r}")
    n_r, n_a = samples_per_patch
    _check_counts(radius_cuts=radius_cuts, azimuth_cuts=azimuth_cuts, samples_radial=n_r, samples_azimuthal=n_a)
    return radius_cuts * n_r, azimuth_cuts * n_a


def _grid_radii(lens, image_size, spacing, radius_cuts, azimuth_cuts, samples_per_patch, fov_deg, inverse, params):
    """The ring radii (px) of a polar grid and its azimuth count."""
    num_rings, num_az = grid_sizes(radius_cuts, azimuth_cuts, samples_per_patch)
    r = ring_radii(
        lens,
        spacing=spacing,
        num_rings=num_rings,
        fov_deg=fov_deg,
        image_size=image_size,
        inverse=inverse,
        params=params,
    )
    return r, num_az


def _polar_axes(lens, **grid_options):
    """The two factors of `polar_grid` (same options and defaults): radii (num_rings,) px, azimuths (num_az, 2)."""
    bound = inspect.signature(polar_grid).bind(lens, **grid_options)
    bound.apply_defaults()
    r, num_az = _grid_radii(**bound.arguments)
    return r, jnp.asarray(azimuth_table(num_az))


def polar_grid(
    lens,
    *,
    image_size: int = 64,
    spacing: str = "g",
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = DEFAULT_FOV_DEG,
    inverse: str = "reference",
    params: GParams | str = G_PUBLISHED,
) -> jax.Array:
    """The polar sample grid of a lens (ξ or a `lens.RadialLens`): (num_rings, num_azimuths, 2) float32 px offsets
    (row, col) from the centre.

    num_rings = radius_cuts · samples_per_patch[0] (400), num_azimuths = azimuth_cuts · samples_per_patch[1] (256).
    Sample (i, k) sits at r_i · (cos φ_k, sin φ_k). Patch (p, q) is rings 25p..25p+24 × azimuths 4q..4q+3.
    """
    r, num_az = _grid_radii(
        lens, image_size, spacing, radius_cuts, azimuth_cuts, samples_per_patch, fov_deg, inverse, params
    )
    return r[:, None, None] * jnp.asarray(azimuth_table(num_az))[None, :, :]


def grid_to_pixels(offsets, image_size: int = 64):
    """Offsets (..., 2) in px from the centre → pixel coordinates of the align-corners image gather.

    A normalised offset u = offset / (S/2) maps to pixel (u + 1)/2 · (S − 1): ±S/2 px lands on the border pixel centres
    (docs/reference.md#sample-grid).
    """
    half = (image_size - 1) / 2
    return half + offsets * (half / (image_size / 2))


IMPLS = ("auto", "xla", "native")


def sample_polar(image, lens, *, impl: str = "auto", **grid_options) -> jax.Array:
    """The image gathered on the polar grid of a lens (ξ or a `lens.RadialLens`): (H, W, C) → (num_rings,
    num_azimuths, C).

    Bilinear in the align-corners convention, zero outside the image, as the published patch embedding samples it.
    `grid_options` are those of `polar_grid` (image_size defaults to the image's height).

    `impl`: "xla" is the pure-jnp gather (`gather.bilinear_rc` on the grid's pixel coordinates, fused by XLA into
    one loop); "native" the compiled CPU kernel of `darswin_jax.native` (1.5-2x faster on an AVX2 / AVX-512 CPU;
    built at its first use, raises if it is not available); "auto" (default) is the XLA gather, unless the
    environment variable DARSWIN_NATIVE=1 asks for the kernel: then it takes the kernel when the computation runs
    on a CPU, the process has a single CPU device and `backend.DEFAULTS["cpu"]` allows it (raising if it cannot be
    built), else the XLA gather. The
    variable is read when the call is traced. The two agree to the float rounding of the sample coordinates
    (~4e-6 px, so ~1e-5 on an image with values in [0, 1]) and have the same derivatives (the kernel's are the XLA
    gather's). The kernel is opaque to XLA: a sharded "native" gather is computed replicated, it does not fuse with
    its neighbours, and `jax.export` refuses its custom call.
    """
    if impl not in IMPLS:
        raise ValueError(f"sample_polar: impl must be one of {IMPLS}, got {impl!r}")
    image = jnp.asarray(image)
    if image.ndim != 3:
        raise ValueError(f"sample_polar takes one image (H, W, C), got shape {image.shape}; vmap over a batch")
    gather.check_image(image, "sample_polar")
    height, width = image.shape[:2]
    if height != width:
        raise ValueError(f"sample_polar needs a square image, got {height}x{width}")
    size = grid_options.pop("image_size", height)
    if size != height:
        raise ValueError(f"image_size={size} does not match the image's {height}x{width}")
    r, cos_sin = _polar_axes(lens, image_size=size, **grid_options)
    if impl == "xla" or jnp.result_type(image.dtype, r.dtype) != jnp.float32:
        if impl == "native":
            raise ValueError(f"sample_polar: the native kernel computes in float32, got an image of {image.dtype}")
        return _gather_xla(image, r, cos_sin, size)
    if impl == "native":
        native.require()
        return _gather_native(image, r, cos_sin.shape[0], size)
    # With several CPU devices the gather may be sharded, which the opaque kernel would undo (XLA replicates a
    # custom call's operands): the XLA gather partitions with its batch.
    if not native.requested() or jax.device_count("cpu") > 1 or not backend.choice("native_polar_gather", "cpu"):
        return _gather_xla(image, r, cos_sin, size)
    status = native.status()
    if not status.ok:
        raise RuntimeError(f"DARSWIN_NATIVE=1 asks for the native polar gather; it is not available: {status.reason}")
    # The platform is known only when the computation is lowered (jit may place it on a GPU): decide then.
    return jax.lax.platform_dependent(
        image,
        r,
        cpu=lambda im, rr: _gather_native(im, rr, cos_sin.shape[0], size),
        default=lambda im, rr: _gather_xla(im, rr, cos_sin, size),
    )


def _gather_xla(image, r, cos_sin, size: int):
    # grid_to_pixels(polar_grid(...)) per axis (elementwise, so bit-identical): the gather then computes the
    # coordinates in its own loop (no (rings, azimuths, 2) array in memory).
    row = grid_to_pixels(r[:, None] * cos_sin[None, :, 0], size)
    col = grid_to_pixels(r[:, None] * cos_sin[None, :, 1], size)
    return gather.bilinear_rc(image, row, col)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _gather_native(image, r, num_azimuths: int, size: int):
    """`_gather_xla` by the compiled kernel (CPU only; `native.status()` must be ok). Batched by vmap natively."""
    table = azimuth_table(num_azimuths)
    half = (size - 1) / 2
    return native.polar_bilinear(image, r, table[:, 0], table[:, 1], centre=half, scale=half / (size / 2))


@_gather_native.defjvp
def _gather_native_jvp(num_azimuths, size, primals, tangents):
    # The kernel's derivatives are the XLA gather's (linear in the tangents, so reverse mode transposes them).
    cos_sin = jnp.asarray(azimuth_table(num_azimuths))
    _, tangent = jax.jvp(lambda im, rr: _gather_xla(im, rr, cos_sin, size), primals, tangents)
    return _gather_native(*primals, num_azimuths, size), tangent


# ----------------------------------------------------------------------------------------------------------------
# The paper's objective for g (eq. 6) and its exhaustive search.


def _objective_terms(theta_max: float, num_theta: int):
    """θ grid on [0, θ_max] and dP/dθ of the normalised lens curve P = ρ_ξ/ρ_ξ(θ_max) at ξ = 0 and ξ = 1."""
    theta = np.linspace(0.0, theta_max, num_theta)
    dp = []
    for xi in (0.0, 1.0):
        drho = (1 + xi * np.cos(theta)) / (np.cos(theta) + xi) ** 2  # d/dθ of sin θ / (cos θ + ξ)
        rho_max = unified_radius_np(theta_max, xi)
        dp.append(drho / rho_max)
    return theta, np.stack(dp)  # [T], [2, T]


def _g_derivative_parts(theta, theta_max, m, n):
    """dp_n/dθ without the factor b, and dq_m/dθ, on the θ grid: shapes [..., T]."""
    x = theta / theta_max
    with np.errstate(divide="ignore", invalid="ignore"):
        dp = n * np.power(x, n - 1) / theta_max
        dq = m * np.power(np.clip(1 - x, 0.0, None), m - 1) / theta_max
    return dp, dq


def g_objective(
    params: GParams | str = G_PUBLISHED, *, fov_deg: float = DEFAULT_FOV_DEG, num_theta: int = 4001
) -> float:
    """The paper's eq. 6 for one constant set: max_θ dP/dg at ξ = 0 plus max_θ dP/dg at ξ = 1.

    P is the unified lens curve normalised to 1 at θ_max, so dP/dg = P'(θ) / g'(θ), evaluated on `num_theta` points
    of [0, θ_max]. Lower is better: the largest step in image radius per step in g (sparsity) at both extremes.
    About 3.31 for G_PUBLISHED and 4.43 for G_PAPER.
    """
    lam, m, n, b = _resolve_params(params)
    theta_max = max_angle(fov_deg)
    theta, dp_lens = _objective_terms(theta_max, num_theta)
    dp, dq = _g_derivative_parts(theta, theta_max, m, n)
    # 0 · ∞ (λ = 0 with n < 1 at θ = 0, or λ = 1 with m < 1 at θ_max) is a term that is absent, not NaN.
    with np.errstate(invalid="ignore"):
        dg = np.where(lam * b == 0, 0.0, lam * b * dp) + np.where(lam == 1, 0.0, (1 - lam) * dq)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(dg > 0, dp_lens / dg, np.inf)
    return float(ratio[0].max() + ratio[1].max())


class GSearchResult(NamedTuple):
    best: GParams
    objective: float
    grid_shape: tuple[int, int, int, int]
    objectives: np.ndarray  # [λ, m, n, b] objective of every grid point


def g_search_grid(b_steps: int = 20) -> dict[str, np.ndarray]:
    """The paper's search grid: λ 10 values in [0, 1], m 60 in [1, 20], n 20 in [0.5, 5], b `b_steps` in [2, 10].

    The paper says 40 steps for b; both published constant sets lie on the 20-step grid (reference_notes §2).
    """
    return {
        "lam": np.linspace(0, 1, 10),
        "m": np.linspace(1, 20, 60),
        "n": np.linspace(0.5, 5, 20),
        "b": np.linspace(2, 10, b_steps),
    }


@jax.jit
def _search_kernel(lam, b, dp, dq, dp_lens):
    # lam [L], b [B], dp [N, T], dq [M, T], dp_lens [2, T] → objective [L, M, N, B].
    def per_lambda(lam_i):
        lam_b = lam_i * b[None, None, :, None]
        # 0 · ∞ is an absent term, not NaN (see g_objective)
        p_term = jnp.where(lam_b == 0, 0.0, lam_b * dp[None, :, None, :])
        q_term = jnp.where(lam_i == 1, 0.0, (1 - lam_i) * dq[:, None, None, :])
        dg = p_term + q_term  # [M, N, B, T]
        inv = jnp.where(dg > 0, 1.0 / dg, jnp.inf)
        return (inv * dp_lens[0]).max(-1) + (inv * dp_lens[1]).max(-1)

    return jax.lax.map(per_lambda, lam)


def search_g_params(
    *,
    b_steps: int = 20,
    fov_deg: float = DEFAULT_FOV_DEG,
    num_theta: int = 1001,
    grid: dict | None = None,
) -> GSearchResult:
    """Exhaustive search of eq. 6 over the paper's grid (vectorised; a few seconds on a CPU).

    `b_steps=40` searches the paper's stated 40-step b axis. `grid` may replace any axis (keys lam, m, n, b).
    """
    axes = g_search_grid(b_steps)
    if grid:
        unknown = set(grid) - set(axes)
        if unknown:
            raise ValueError(f"unknown search axes {sorted(unknown)}; use lam, m, n, b")
        axes.update({k: np.asarray(v, np.float64) for k, v in grid.items()})
    theta_max = max_angle(fov_deg)
    theta, dp_lens = _objective_terms(theta_max, num_theta)
    dp, _ = _g_derivative_parts(theta[None], theta_max, 1.0, axes["n"][:, None])
    _, dq = _g_derivative_parts(theta[None], theta_max, axes["m"][:, None], 1.0)
    obj = np.asarray(
        _search_kernel(
            jnp.asarray(axes["lam"], jnp.float32),
            jnp.asarray(axes["b"], jnp.float32),
            jnp.asarray(dp, jnp.float32),
            jnp.asarray(dq, jnp.float32),
            jnp.asarray(dp_lens, jnp.float32),
        ),
        np.float64,
    )
    i = np.unravel_index(np.argmin(obj), obj.shape)
    best = GParams(float(axes["lam"][i[0]]), float(axes["m"][i[1]]), float(axes["n"][i[2]]), float(axes["b"][i[3]]))
    # Re-score the winner in float64 on a finer θ grid so the reported figure is comparable with g_objective.
    return GSearchResult(best, g_objective(best, fov_deg=fov_deg), obj.shape, obj)


# ----------------------------------------------------------------------------------------------------------------
# Sparsity of a sampling for a lens.


def sample_gaps(
    lens,
    *,
    spacing: str = "g",
    image_size: int = 64,
    radius_cuts: int = 16,
    azimuth_cuts: int = 64,
    samples_per_patch: tuple[int, int] = (25, 4),
    fov_deg: float = DEFAULT_FOV_DEG,
    inverse: str = "reference",
    params: GParams | str = G_PUBLISHED,
) -> dict[str, jax.Array]:
    """Largest gaps (px) between neighbouring samples of the polar grid of lens ξ.

    "radial": the largest distance between consecutive rings; "azimuthal": the largest arc chord between
    neighbouring azimuths (on the outermost ring); "max": the larger of the two. The radial gap is the paper's
    sparsity story (fig. 3): large holes where the lens compresses the samples' spread.
    """
    r, num_az = _grid_radii(
        lens, image_size, spacing, radius_cuts, azimuth_cuts, samples_per_patch, fov_deg, inverse, params
    )
    radial = jnp.max(jnp.diff(r))
    azimuthal = 2 * r[-1] * jnp.sin(jnp.pi / num_az)
    return {"radial": radial, "azimuthal": azimuthal, "max": jnp.maximum(radial, azimuthal)}


def sparsity(lens, **options) -> jax.Array:
    """The largest radial gap (px) between neighbouring sample rings of lens ξ (see `sample_gaps`)."""
    return sample_gaps(lens, **options)["radial"]


# ----------------------------------------------------------------------------------------------------------------
# Command line: python -m darswin_jax.sampling search


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m darswin_jax.sampling", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    search = sub.add_parser("search", help="the paper's exhaustive search for the g constants (eq. 6)")
    search.add_argument(
        "--b-steps",
        type=int,
        default=20,
        choices=(20, 40),
        help="steps of the b axis: 20 (the grid both constant sets lie on) or 40 (the paper's text)",
    )
    search.add_argument("--fov-deg", type=float, default=DEFAULT_FOV_DEG)
    search.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    result = search_g_params(b_steps=args.b_steps, fov_deg=args.fov_deg)
    seconds = time.perf_counter() - start
    report = {
        "published": {
            "params": G_PUBLISHED._asdict(),
            "objective": g_objective(G_PUBLISHED, fov_deg=args.fov_deg),
        },
        "paper": {"params": G_PAPER._asdict(), "objective": g_objective(G_PAPER, fov_deg=args.fov_deg)},
        "best": {"params": result.best._asdict(), "objective": result.objective},
        "grid_points": int(np.prod(result.grid_shape)),
        "seconds": round(seconds, 3),
    }
    if args.json:
        print(json.dumps(report))
        return 0
    for name in ("published", "paper", "best"):
        p = report[name]["params"]
        print(
            f"{name:>9}: lambda={p['lam']:.4f} m={p['m']:.4f} n={p['n']:.4f} b={p['b']:.4f}"
            f"  objective={report[name]['objective']:.4f}"
        )
    print(f"searched {report['grid_points']:,} grid points in {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
