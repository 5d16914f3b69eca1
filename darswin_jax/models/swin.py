"""Polar Swin stages: window attention with the angular relative bias, shifted windows, merging, expanding.

Token grids are (radial, azimuth) = (H, W), tokens flattened radial-major (index p·W + q), channels last.

A stage's blocks are identical in shape, so their parameters are stacked along a leading block axis and the
stage runs as one `jax.lax.scan` over its blocks: one compiled body per stage whatever its depth. The body takes
the block's parity as an input and applies the shifted block's roll and mask by selection, so the scan consumes
the stacked parameters exactly as stored: autodiff then reads them directly in the backward pass instead of
saving a per-block copy of every weight (about 380 MB for the paper model at batch 8), and the gradients come out
already stacked.

Work the published model does that changes nothing is skipped here (each skip is exact):
- a relative-bias table whose window extent is 1 on its axis is constant per head inside every window, so
  softmax cancels it (radial tables of windows one ring high, azimuth tables of windows one token wide); the
  tables stay parameters (for conversion) but are not computed;
- a cyclic roll by a multiple of the grid size is the identity, and a radial roll of windows one ring high only
  permutes whole windows (their masks do not depend on the ring), so neither is executed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax import backend
from darswin_jax.models.config import StageGeometry
from darswin_jax.models.layers import drop_path, trunc_normal
from darswin_jax.models.ops import layer_norm, linear, ln_linear, ln_mlp, scan_blocks, softmax

__all__ = [
    "PatchExpanding",
    "PatchMerging",
    "SwinStage",
    "executed_shift",
    "relative_bias_tables",
    "shift_window_mask",
]

MASK_VALUE = -100.0  # Swin's additive mask between tokens of different shifted slices


def executed_shift(geo: StageGeometry) -> tuple[int, int]:
    """The part of the published cyclic shift that is not a no-op (see the module docstring)."""
    (height, width), (wh, ww), (sh, sw) = geo.grid, geo.window, geo.shift
    eh = sh % height if wh > 1 else 0
    ew = sw % width if ww > 1 else 0
    return eh, ew


def shift_window_mask(geo: StageGeometry, *, executed: tuple[int, int] | None = None) -> np.ndarray:
    """Additive attention mask (nW, T, T) of the shifted block: 0 within a Swin slice, −100 across slices.

    The published mask labels the grid after the full cyclic roll by −shift with Swin's three slices per axis
    (not circular). `executed` is the roll actually performed (default: the full shift); the labels are mapped to
    that frame so that the same tokens meet the same mask. Windows in row-major order of the window grid.
    """
    (height, width), (wh, ww), (sh, sw) = geo.grid, geo.window, geo.shift
    eh, ew = (sh, sw) if executed is None else executed
    labels = np.zeros((height, width), np.int64)
    count = 0
    for hs in (slice(0, -wh), slice(-wh, -sh), slice(-sh, None)):
        for ws in (slice(0, -ww), slice(-ww, -sw), slice(-sw, None)):
            labels[hs, ws] = count
            count += 1
    # Token at executed-frame position (a, b) sits at (a + eh − sh, b + ew − sw) in the fully rolled frame.
    rows = (np.arange(height) + eh - sh) % height
    cols = (np.arange(width) + ew - sw) % width
    labels = labels[rows][:, cols]
    win = labels.reshape(height // wh, wh, width // ww, ww).transpose(0, 2, 1, 3).reshape(-1, wh * ww)
    return np.where(win[:, :, None] != win[:, None, :], MASK_VALUE, 0.0).astype(np.float32)


def _offset_tables(geo: StageGeometry, radius_cuts: int, theta_max: float):
    """Static per-axis (index, cos, sin) tables (T, T) of the angular relative bias, or None for a dead axis."""
    wh, ww = geo.window
    rows = np.repeat(np.arange(wh), ww)
    cols = np.tile(np.arange(ww), wh)
    d_r = rows[:, None] - rows[None, :]
    d_a = cols[:, None] - cols[None, :]
    azimuth = radial = None
    if ww > 1:
        phase = 2 * np.pi * d_a / geo.grid[1]
        # Published row order: signed offset, negative offsets wrapping to the end of the table.
        azimuth = (np.mod(d_a, geo.rows_azimuth), np.cos(phase), np.sin(phase))
    if wh > 1:
        phase = d_r * theta_max / radius_cuts
        radial = (np.mod(d_r, geo.rows_radial), np.cos(phase), np.sin(phase))
    return azimuth, radial


def relative_bias_tables(
    tables: dict[str, jax.Array],
    geo: StageGeometry,
    *,
    radius_cuts: int,
    theta_max: float,
    dead: bool = False,
) -> jax.Array:
    """Angular relative position bias (heads, T, T) from one block's tables a_p, b_p (azimuth), a_r, b_r (radial).

    B[h, i, j] = a_p[Δa]·cos(2πΔa/W) + b_p[Δa]·sin(2πΔa/W) + a_r[Δr]·cos(Δr·θmax/H) + b_r[Δr]·sin(Δr·θmax/H),
    Δ = offset of token i minus token j inside the window. With dead=True the softmax-invariant constant
    terms are included as well (for checking that dropping them is exact).
    """
    wh, ww = geo.window
    azimuth, radial = _offset_tables(geo, radius_cuts, theta_max)
    t = wh * ww
    bias = jnp.zeros((geo.heads, t, t), jnp.float32)
    if dead:  # the constant terms: Δ = 0 on a one-token axis
        if azimuth is None:
            bias = bias + tables["a_p"][0][:, None, None]
        if radial is None:
            bias = bias + tables["a_r"][0][:, None, None]
    for axis, (a, b) in ((azimuth, ("a_p", "b_p")), (radial, ("a_r", "b_r"))):
        if axis is None:
            continue
        index, cos, sin = axis
        ta, tb = tables[a][index], tables[b][index]  # [T, T, heads]
        bias = bias + jnp.moveaxis(ta * cos[..., None] + tb * sin[..., None], -1, 0).astype(jnp.float32)
    return bias


def _partition(x: jax.Array, grid, window) -> jax.Array:
    """(B, H·W, C) → (B, nW, T, C) windows in row-major order of the window grid."""
    (height, width), (wh, ww) = grid, window
    b, _, c = x.shape
    x = x.reshape(b, height // wh, wh, width // ww, ww, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, -1, wh * ww, c)


def _merge(x: jax.Array, grid, window) -> jax.Array:
    """Inverse of `_partition`: (B, nW, T, C) → (B, H·W, C)."""
    (height, width), (wh, ww) = grid, window
    b, _, _, c = x.shape
    x = x.reshape(b, height // wh, width // ww, wh, ww, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, height * width, c)


def _roll(x: jax.Array, grid, shift, sign: int) -> jax.Array:
    """Cyclic roll of a (B, H·W, C) token grid by sign·shift (no-op axes skipped)."""
    eh, ew = shift
    if eh == 0 and ew == 0:
        return x
    b, _, c = x.shape
    x = x.reshape(b, grid[0], grid[1], c)
    x = jnp.roll(x, (sign * eh, sign * ew), axis=(1, 2))
    return x.reshape(b, grid[0] * grid[1], c)


_BLOCK_PARAMS = (
    "norm1_scale", "norm1_bias", "qkv_kernel", "qkv_bias", "a_p", "b_p", "a_r", "b_r", "proj_kernel",
    "proj_bias", "norm2_scale", "norm2_bias", "fc1_kernel", "fc1_bias", "fc2_kernel", "fc2_bias",
)  # fmt: skip


class SwinStage(nnx.Module):
    """`depth` pre-norm Swin blocks on one token grid, alternately unshifted and shifted.

    Parameters are stacked with a leading block axis (depth, ...). Call: x (B, H·W, C) → (B, H·W, C).
    """

    def __init__(
        self,
        geo: StageGeometry,
        depth: int,
        *,
        mlp_ratio: float,
        qkv_bias: bool,
        drop_rates: tuple[float, ...],
        layernorm_eps: float,
        radius_cuts: int,
        theta_max: float,
        rngs: nnx.Rngs,
        remat: bool | None = False,
        remat_index: int = 0,
        pos_conv: bool = False,
    ):
        if depth % 2:
            raise ValueError(f"SwinStage: depth must be even (unshifted/shifted pairs), got {depth}")
        self.geo = geo
        self.depth = depth
        self.eps = layernorm_eps
        self.radius_cuts = radius_cuts
        self.theta_max = theta_max
        self.drop_rates = tuple(float(r) for r in drop_rates)
        # None: the platform's choice for encoder stage `remat_index`, read when traced (`darswin_jax.backend`).
        self.remat = remat
        self.remat_index = remat_index
        self.deterministic = False
        c, heads, hidden = geo.dim, geo.heads, int(geo.dim * mlp_ratio)

        def normal(shape, std=0.02):
            return nnx.Param(trunc_normal(rngs.params(), (depth, *shape), std))

        def const(shape, value):
            return nnx.Param(jnp.full((depth, *shape), value, jnp.float32))

        self.norm1_scale, self.norm1_bias = const((c,), 1.0), const((c,), 0.0)
        self.qkv_kernel = normal((c, 3 * c))
        self.qkv_bias = const((3 * c,), 0.0) if qkv_bias else None
        self.a_p, self.b_p = normal((geo.rows_azimuth, heads)), normal((geo.rows_azimuth, heads))
        self.a_r, self.b_r = normal((geo.rows_radial, heads)), normal((geo.rows_radial, heads))
        self.proj_kernel, self.proj_bias = normal((c, c)), const((c,), 0.0)
        self.norm2_scale, self.norm2_bias = const((c,), 1.0), const((c,), 0.0)
        self.fc1_kernel, self.fc1_bias = normal((c, hidden)), const((hidden,), 0.0)
        self.fc2_kernel, self.fc2_bias = normal((hidden, c)), const((c,), 0.0)
        self.rngs = rngs.dropout.fork() if any(r > 0 for r in self.drop_rates) else None
        if pos_conv:
            self.pos_kernel = nnx.Param(trunc_normal(rngs.params(), (3, 3, c)))
            self.pos_bias = nnx.Param(jnp.zeros((c,), jnp.float32))
        else:
            self.pos_kernel = self.pos_bias = None

    def block_params(self) -> dict[str, jax.Array]:
        """The stacked parameters as a dict of (depth, ...) arrays (qkv_bias absent when disabled)."""
        out = {}
        for name in _BLOCK_PARAMS:
            var = getattr(self, name)
            if var is not None:
                out[name] = var[...]
        return out

    def _attention(self, x: jax.Array, p: dict, shifted, bias: jax.Array) -> jax.Array:
        """LayerNorm + window attention of x (B, H·W, C); `shifted` is a Python bool or a traced boolean.

        The qkv and output projections act per token, so they run on the token grid (before the roll and window
        partition, after the merge and roll back), where the fused LayerNorm + matmul applies.
        """
        geo = self.geo
        heads, c = geo.heads, geo.dim
        hd = c // heads
        shift = executed_shift(geo)
        qkv_bias = p["qkv_bias"] if "qkv_bias" in p else jnp.zeros((3 * c,), x.dtype)
        qkv = ln_linear(x, p["norm1_scale"], p["norm1_bias"], p["qkv_kernel"], qkv_bias, self.eps)
        qkv = _select_roll(qkv, geo.grid, shift, -1, shifted)
        qkv = _partition(qkv, geo.grid, geo.window)  # [B, nW, T, 3C]
        b, nw, t, _ = qkv.shape
        qkv = qkv.reshape(b, nw, t, 3, heads, hd)
        # split, not indexing: its transpose is one concatenation (indexing's is three zero-padded adds)
        q, k, v = (t.squeeze(3) for t in jnp.split(qkv, 3, axis=3))
        q = q * (hd**-0.5)
        logits = jnp.einsum("bwthd,bwshd->bwhts", q, k) + bias
        mask = shift_window_mask(geo, executed=shift)
        if mask.any() and shifted is not False:
            mask = jnp.asarray(mask)[None, :, None]
            logits = logits + (mask if shifted is True else jax.lax.select_n(shifted, jnp.zeros_like(mask), mask))
        attn = softmax(logits)
        out = jnp.einsum("bwhts,bwshd->bwthd", attn, v).reshape(b, nw, t, c)
        out = _select_roll(_merge(out, geo.grid, geo.window), geo.grid, shift, +1, shifted)
        return linear(out, p["proj_kernel"], p["proj_bias"])

    def _block(self, x, p, odd, rate, key):
        """One block; `odd` (a Python bool or traced boolean) shifts its windows."""
        geo = self.geo
        bias = relative_bias_tables(p, geo, radius_cuts=self.radius_cuts, theta_max=self.theta_max)
        h = self._attention(x, p, odd, bias)
        if key is not None:
            h = drop_path(h, rate, jax.random.fold_in(key, 0))
        x = x + h
        h = ln_mlp(
            x, p["norm2_scale"], p["norm2_bias"], p["fc1_kernel"], p["fc1_bias"], p["fc2_kernel"], p["fc2_bias"],
            self.eps,
        )  # fmt: skip
        if key is not None:
            h = drop_path(h, rate, jax.random.fold_in(key, 1))
        return x + h

    def block(self, x: jax.Array, index: int) -> jax.Array:
        """Block `index` alone (no drop path): x (B, H·W, C) → (B, H·W, C). For inspection and tests."""
        p = jax.tree.map(lambda a: a[index], self.block_params())
        return self._block(x, p, odd=bool(index % 2), rate=0.0, key=None)

    def position_conv(self, x: jax.Array) -> jax.Array:
        """x + depthwise 3x3 conv of x on the (radial, azimuth) grid (`_grid_conv`)."""
        return x + _grid_conv(x, self.geo.grid, self.pos_kernel[...], self.pos_bias[...])

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.pos_kernel is not None:
            x = self.position_conv(x)
        params = self.block_params()
        rates = jnp.asarray(self.drop_rates, jnp.float32)
        odd = jnp.arange(self.depth) % 2 == 1
        stochastic = not self.deterministic and self.rngs is not None
        keys = jax.random.split(self.rngs(), self.depth) if stochastic else None

        def body(x, xs):
            p, s, r, k = xs
            return self._block(x, p, odd=s, rate=r, key=k), None

        remat = backend.remat_stage(None, self.remat_index) if self.remat is None else self.remat
        if remat:
            x, _ = jax.lax.scan(jax.checkpoint(body), x, (params, odd, rates, keys))
            return x
        return scan_blocks(lambda x, p, a: body(x, (p, *a))[0], x, params, (odd, rates, keys))


def _grid_conv(x: jax.Array, grid, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """Depthwise 3x3 conv (kernel (3, 3, C), bias (C,)) of x (B, H·W, C) on the (radial, azimuth) grid: circular in
    azimuth, zero-padded at the centre and the rim."""
    (height, width), c = grid, x.shape[-1]
    g = x.reshape(x.shape[0], height, width, c)
    g = jnp.concatenate([jnp.zeros_like(g[:, :1]), g, jnp.zeros_like(g[:, :1])], axis=1)
    g = jnp.concatenate([g[:, :, -1:], g, g[:, :, :1]], axis=2)
    out = sum(g[:, i : i + height, j : j + width] * kernel[i, j] for i in range(3) for j in range(3))
    return (out + bias).reshape(x.shape)


def _select_roll(x: jax.Array, grid, shift, sign: int, shifted) -> jax.Array:
    """`_roll` when `shifted` (a Python bool, or a traced boolean selecting between the rolled and plain grid)."""
    if shifted is False or shift == (0, 0):
        return x
    rolled = _roll(x, grid, shift, sign)
    return rolled if shifted is True else jax.lax.select_n(shifted, x, rolled)  # a scalar predicate: nothing saved


class PatchMerging(nnx.Module):
    """Concatenate `factor` consecutive azimuth tokens (in order) → LayerNorm(f·C) → Linear(f·C → 2C), no bias.

    x (B, H·W, C) on grid (H, W) → (B, H·W/f, 2C).
    """

    def __init__(self, dim: int, *, factor: int, layernorm_eps: float, rngs: nnx.Rngs):
        self.factor = factor
        self.eps = layernorm_eps
        self.norm_scale = nnx.Param(jnp.ones((factor * dim,), jnp.float32))
        self.norm_bias = nnx.Param(jnp.zeros((factor * dim,), jnp.float32))
        self.reduction = nnx.Param(trunc_normal(rngs.params(), (factor * dim, 2 * dim)))

    def __call__(self, x: jax.Array) -> jax.Array:
        b, length, c = x.shape
        x = x.reshape(b, length // self.factor, self.factor * c)  # tokens 4j..4j+3 side by side
        return layer_norm(x, self.norm_scale[...], self.norm_bias[...], self.eps) @ self.reduction[...]


class PatchExpanding(nnx.Module):
    """Linear(C → 2C), no bias, split into `factor` azimuth tokens of 2C/f (token (r, w) → (r, f·w + p)), LayerNorm.

    x (B, H·W, C) → (B, H·W·f, 2C/f).
    """

    def __init__(self, dim: int, *, factor: int, layernorm_eps: float, rngs: nnx.Rngs):
        if (2 * dim) % factor:
            raise ValueError(f"PatchExpanding: 2·dim = {2 * dim} is not divisible by factor {factor}")
        self.factor = factor
        self.eps = layernorm_eps
        out = 2 * dim // factor
        self.expand = nnx.Param(trunc_normal(rngs.params(), (dim, 2 * dim)))
        self.norm_scale = nnx.Param(jnp.ones((out,), jnp.float32))
        self.norm_bias = nnx.Param(jnp.zeros((out,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        b, length, c = x.shape
        x = (x @ self.expand[...]).reshape(b, length * self.factor, 2 * c // self.factor)
        return layer_norm(x, self.norm_scale[...], self.norm_bias[...], self.eps)
