"""The Cartesian baselines of the paper's experiments (docs/model.md#baselines), built from Flax NNX layers.

    model = SwinUnet(baseline_config("swin", "tiny"), rngs=nnx.Rngs(params=0, dropout=1))
    depth = model(image, lens)   # (B, 64, 64, 3) normalised, (B,) ξ or a lens batch → (B, 64, 64) metres

- `SwinUnet`: Swin-Unet (Cao et al. 2021) on the Cartesian pixel grid: 2x2 patches, 4x4 windows (shifted in every
  other block), patch merging down and patch expanding up with skip connections, a final 2x patch expanding and
  DarSwin-Unet's residual depth head. `undistort=True` is Swin(undis)-Unet: the network sees the fisheye undistorted
  to a partial cubemap (`darswin_jax.cubemap`) and its depth is mapped back onto the fisheye pixels.
- `UperNet`: a Swin (or, with `deformable=True`, DAT: Xia et al. 2022) encoder with a UPerNet decoder (Xiao et al.
  2018: pyramid pooling on the last stage, an FPN over all four, their fusion), then the same depth head;
  `undistort=True` as above.
- `CnnUnet`: a plain convolutional U-Net (Ronneberger et al. 2015).

Every model takes (image, lens) like DarSwin-Unet minus the k-NN table: only the undistorting models read the lens, to
build their undistortion and re-projection grids inside the forward (traced: one compilation serves every lens).
Outputs are max_depth · sigmoid(logits), in (0, max_depth) metres. Feature maps are (B, H, W, C) channels-last.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax import cubemap, gather
from darswin_jax.lens import RadialLens, as_lens, lens_shape
from darswin_jax.models.baseline_config import CnnUnetConfig, SwinBaselineConfig
from darswin_jax.models.config import StageGeometry
from darswin_jax.models.darswin_unet import ResidualHead
from darswin_jax.models.layers import drop_path
from darswin_jax.models.swin import shift_window_mask

__all__ = [
    "CnnClassifier",
    "CnnUnet",
    "DeformableAttention",
    "SwinClassifier",
    "SwinEncoder",
    "SwinUnet",
    "UperNet",
    "WindowAttention",
]

_TRUNC = nnx.initializers.truncated_normal(stddev=0.02)  # Swin's Linear init (bias zero)


def _linear(din: int, dout: int, *, rngs: nnx.Rngs, use_bias: bool = True) -> nnx.Linear:
    return nnx.Linear(din, dout, use_bias=use_bias, kernel_init=_TRUNC, rngs=rngs)


def _layer_norm(dim: int, eps: float, rngs: nnx.Rngs) -> nnx.LayerNorm:
    return nnx.LayerNorm(dim, epsilon=eps, rngs=rngs)


def _gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)  # PyTorch's nn.GELU


# ---------------------------------------------------------------------------------------------------------------------
# Attention
def _partition(x: jax.Array, window: int) -> jax.Array:
    """(B, H, W, C) → (B, nW, T, C), windows in row-major order of the window grid."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // window, window, w // window, window, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, -1, window * window, c)


def _unpartition(x: jax.Array, window: int, h: int, w: int) -> jax.Array:
    """Inverse of `_partition`: (B, nW, T, C) → (B, H, W, C)."""
    b, _, _, c = x.shape
    x = x.reshape(b, h // window, w // window, window, window, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


def _relative_index(window: int) -> np.ndarray:
    """Swin's relative position index (T, T) into a ((2w − 1)², heads) bias table."""
    coords = np.stack(np.meshgrid(np.arange(window), np.arange(window), indexing="ij")).reshape(2, -1)
    rel = coords[:, :, None] - coords[:, None, :] + window - 1
    return rel[0] * (2 * window - 1) + rel[1]


class WindowAttention(nnx.Module):
    """Swin's (shifted) window attention with a learnt relative position bias on a (grid, grid) token map.

    x (B, H, W, C) → (B, H, W, C). `shift` > 0: the map is rolled by −shift first and Swin's mask keeps apart the
    tokens that the roll brought together.
    """

    def __init__(self, dim: int, heads: int, *, grid: int, window: int, shift: int, qkv_bias: bool, rngs: nnx.Rngs):
        self.heads, self.window, self.shift = heads, window, shift
        self.qkv = _linear(dim, 3 * dim, use_bias=qkv_bias, rngs=rngs)
        self.proj = _linear(dim, dim, rngs=rngs)
        self.bias_table = nnx.Param(_TRUNC(rngs.params(), ((2 * window - 1) ** 2, heads)))

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        heads, window, shift = self.heads, self.window, self.shift
        if shift:
            x = jnp.roll(x, (-shift, -shift), axis=(1, 2))
        qkv = _partition(self.qkv(x), window)  # [B, nW, T, 3C]
        nw, t = qkv.shape[1:3]
        q, k, v = jnp.split(qkv.reshape(b, nw, t, 3, heads, c // heads), 3, axis=3)
        q, k, v = q[:, :, :, 0], k[:, :, :, 0], v[:, :, :, 0]  # [B, nW, T, heads, hd]
        logits = jnp.einsum("bwthd,bwshd->bwhts", q * (c // heads) ** -0.5, k)
        bias = jnp.moveaxis(self.bias_table[...][_relative_index(window)], -1, 0)  # [heads, T, T]
        logits = logits + bias
        if shift:
            geo = StageGeometry((h, w), c, heads, (window, window), (shift, shift), 0, 0)
            logits = logits + jnp.asarray(shift_window_mask(geo))[None, :, None]  # [1, nW, 1, T, T]
        out = jnp.einsum("bwhts,bwshd->bwthd", jax.nn.softmax(logits, axis=-1), v).reshape(b, nw, t, c)
        out = _unpartition(out, window, h, w)
        if shift:
            out = jnp.roll(out, (shift, shift), axis=(1, 2))
        return self.proj(out)


class DeformableAttention(nnx.Module):
    """DAT's deformable multi-head attention (Xia et al. 2022), one offset group, reference points on the token grid.

    An offset network (depthwise 3x3 conv, LayerNorm, GELU, linear → 2) moves every reference point of the (H, W)
    token grid by at most `offset_range` tokens (tanh); the keys and values are projected from the feature map
    sampled bilinearly at the moved points (zero outside the map), every query attends to all of them, and the
    deformable relative position bias is DAT's: a learnt (2H − 1, 2W − 1) table per head, read bilinearly at each
    query-key displacement. x (B, H, W, C) → (B, H, W, C).
    """

    def __init__(self, dim: int, heads: int, *, grid: int, offset_range: float, qkv_bias: bool, rngs: nnx.Rngs):
        self.heads, self.grid, self.offset_range = heads, grid, float(offset_range)
        self.q = _linear(dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.k = _linear(dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.v = _linear(dim, dim, use_bias=qkv_bias, rngs=rngs)
        self.proj = _linear(dim, dim, rngs=rngs)
        self.offset_conv = nnx.Conv(dim, dim, (3, 3), feature_group_count=dim, padding="SAME", rngs=rngs)
        self.offset_norm = nnx.LayerNorm(dim, epsilon=1e-5, rngs=rngs)
        self.offset_out = nnx.Linear(dim, 2, use_bias=False, rngs=rngs)
        self.bias_table = nnx.Param(_TRUNC(rngs.params(), (2 * grid - 1, 2 * grid - 1, heads)))

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        heads, hd = self.heads, c // self.heads
        q = self.q(x)
        offset = self.offset_range * jnp.tanh(self.offset_out(_gelu(self.offset_norm(self.offset_conv(q)))))
        ref = jnp.stack(jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij"), axis=-1).astype(x.dtype)
        points = (ref + offset).reshape(b, h * w, 2)  # [B, N, 2] (row, col) in tokens
        sampled = jax.vmap(gather.bilinear)(x, points)  # [B, N, C]
        k = self.k(sampled).reshape(b, h * w, heads, hd)
        v = self.v(sampled).reshape(b, h * w, heads, hd)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q.reshape(b, h * w, heads, hd) * hd**-0.5, k)
        # Query-key displacement in tokens → the bias table, centred at (H − 1, W − 1).
        disp = ref.reshape(1, h * w, 1, 2) - points[:, None, :, :] + jnp.asarray([h - 1, w - 1], x.dtype)
        bias = gather.bilinear(self.bias_table[...], disp.reshape(-1, 2)).reshape(b, h * w, h * w, heads)
        logits = logits + jnp.moveaxis(bias, -1, 1)
        out = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits, axis=-1), v).reshape(b, h, w, c)
        return self.proj(out)


class Block(nnx.Module):
    """A pre-norm transformer block around an attention module: x + attn(LN x), then x + MLP(LN x), with drop path.
    x (B, H, W, C) → (B, H, W, C)."""

    def __init__(self, attention: nnx.Module, dim: int, *, mlp_ratio: float, drop_rate: float, eps: float,
                 rngs: nnx.Rngs):  # fmt: skip
        hidden = int(dim * mlp_ratio)
        self.norm1 = _layer_norm(dim, eps, rngs)
        self.attention = attention
        self.norm2 = _layer_norm(dim, eps, rngs)
        self.fc1 = _linear(dim, hidden, rngs=rngs)
        self.fc2 = _linear(hidden, dim, rngs=rngs)
        self.drop_rate = float(drop_rate)
        self.deterministic = False
        self.rngs = rngs.dropout.fork() if drop_rate > 0 else None

    def _drop(self, h: jax.Array) -> jax.Array:
        if self.rngs is None or self.deterministic:
            return h
        return drop_path(h, self.drop_rate, self.rngs())

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x + self._drop(self.attention(self.norm1(x)))
        return x + self._drop(self.fc2(_gelu(self.fc1(self.norm2(x)))))


def _stage_blocks(config: SwinBaselineConfig, stage: int, *, deformable: bool, rngs: nnx.Rngs) -> nnx.List:
    """The blocks of one stage: alternately plain and shifted windows (Swin), or plain windows and deformable
    attention in DAT's deformable stages."""
    dim, heads = config.stage_dims()[stage], config.num_heads[stage]
    grid = config.stage_grids()[stage]
    window, shift = config.stage_window(stage)
    blocks = []
    for i, rate in enumerate(config.drop_path_rates()[stage]):
        if i % 2 and deformable and stage in config.deformable_stages:
            attn = DeformableAttention(
                dim, heads, grid=grid, offset_range=config.offset_range, qkv_bias=config.qkv_bias, rngs=rngs
            )
        else:
            attn = WindowAttention(
                dim, heads, grid=grid, window=window, shift=shift if i % 2 else 0, qkv_bias=config.qkv_bias,
                rngs=rngs,
            )  # fmt: skip
        blocks.append(Block(attn, dim, mlp_ratio=config.mlp_ratio, drop_rate=rate, eps=config.layernorm_eps, rngs=rngs))
    return nnx.List(blocks)


class PatchMerging(nnx.Module):
    """Swin's patch merging: each 2x2 group of tokens concatenated, LayerNorm(4C), Linear(4C → 2C) without bias.
    (B, H, W, C) → (B, H/2, W/2, 2C)."""

    def __init__(self, dim: int, *, eps: float, rngs: nnx.Rngs):
        self.norm = _layer_norm(4 * dim, eps, rngs)
        self.reduction = _linear(4 * dim, 2 * dim, use_bias=False, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        # Swin's order of the four: (0, 0), (1, 0), (0, 1), (1, 1)
        x = x.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 4, 2, 5).reshape(b, h // 2, w // 2, 4 * c)
        return self.reduction(self.norm(x))


class PatchExpanding(nnx.Module):
    """Swin-Unet's patch expanding: Linear(C → f²·C_out) without bias, each token split into f x f tokens of C_out,
    LayerNorm. (B, H, W, C) → (B, f·H, f·W, C_out); Swin-Unet uses f = 2, C_out = C/2 between stages, and its final
    expansion f = patch size, C_out = C."""

    def __init__(self, dim: int, out_dim: int, *, factor: int, eps: float, rngs: nnx.Rngs):
        self.factor, self.out_dim = factor, out_dim
        self.expand = _linear(dim, factor * factor * out_dim, use_bias=False, rngs=rngs)
        self.norm = _layer_norm(out_dim, eps, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, _ = x.shape
        f, c = self.factor, self.out_dim
        x = self.expand(x).reshape(b, h, w, f, f, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, h * f, w * f, c)
        return self.norm(x)


class SwinEncoder(nnx.Module):
    """Patch embedding (a conv with kernel = stride = patch size, LayerNorm) and the Swin (or DAT) stages with patch
    merging between them. image (B, S, S, Cin) → (inputs, outputs): each stage's input and output maps."""

    def __init__(self, config: SwinBaselineConfig, *, deformable: bool = False, rngs: nnx.Rngs):
        config.validate()
        if deformable and not all(s < config.num_stages for s in config.deformable_stages):
            raise ValueError(
                f"SwinEncoder: deformable_stages {config.deformable_stages} must be stage indices in [0, "
                f"{config.num_stages})"
            )
        p, self.deformable = config.patch_size, deformable
        self.patch_embed = nnx.Conv(config.in_chans, config.embed_dim, (p, p), strides=(p, p), padding="VALID",
                                    rngs=rngs)  # fmt: skip
        self.embed_norm = _layer_norm(config.embed_dim, config.layernorm_eps, rngs)
        self.stages = nnx.List(
            [_stage_blocks(config, i, deformable=deformable, rngs=rngs) for i in range(config.num_stages)]
        )
        self.merges = nnx.List([PatchMerging(d, eps=config.layernorm_eps, rngs=rngs) for d in config.stage_dims()[:-1]])

    def __call__(self, image: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
        x = self.embed_norm(self.patch_embed(image))
        inputs, outputs = [], []
        for i, blocks in enumerate(self.stages):
            inputs.append(x)
            for block in blocks:
                x = block(x)
            outputs.append(x)
            if i < len(self.merges):
                x = self.merges[i](x)
        return inputs, outputs


# ---------------------------------------------------------------------------------------------------------------------
# The models
def _check_inputs(name: str, config, image: jax.Array, lens) -> None:
    size, cin = config.image_size, config.in_chans
    if image.ndim != 4 or image.shape[1:] != (size, size, cin):
        raise ValueError(f"{name}: image must have shape (B, {size}, {size}, {cin}), got {tuple(image.shape)}")
    fixed = isinstance(lens, RadialLens) and not dataclasses.fields(lens)  # one lens for every image
    if not fixed and lens_shape(lens) != (image.shape[0],):
        raise ValueError(
            f"{name}: the lens must have shape ({image.shape[0]},) (or be a lens batch of that shape), got "
            f"{lens_shape(lens)}"
        )
    as_lens(lens).check(config.fov_deg)


def _inputs(model: nnx.Module, image: jax.Array, lens) -> tuple[jax.Array, jax.Array | RadialLens]:
    """(image, lens) as arrays (a lens as it is), checked against the model's config."""
    image = jnp.asarray(image)
    lens = lens if isinstance(lens, RadialLens) else jnp.asarray(lens)
    _check_inputs(type(model).__name__, model.config, image, lens)
    return image, lens


def _per_lens(fn, batch: jax.Array, curve: RadialLens) -> jax.Array:
    """vmap `fn(item, curve)` over the batch, the lens mapped with it unless it is one lens for every image."""
    if not dataclasses.fields(curve):  # one lens without parameters for the whole batch
        return jax.vmap(lambda item: fn(item, curve))(batch)
    return jax.vmap(fn)(batch, curve)


def _canvas(config, image: jax.Array, curve: RadialLens) -> jax.Array:
    """The partial cubemap of each fisheye image under its lens, (B, S, S, C)."""
    size, fov = config.image_size, config.fov_deg
    return _per_lens(lambda im, c: cubemap.to_cubemap(im, c, size=size, fov_deg=fov), image, curve)


class _DepthModel(nnx.Module):
    """(image, lens) → depth (B, S, S) = max_depth · sigmoid(logits(image)); with `undistort`, the logits network runs
    on the partial cubemap of each image under its lens and its depth is read back at the fisheye pixels."""

    def logits(self, image: jax.Array) -> jax.Array:
        raise NotImplementedError

    def __call__(self, image: jax.Array, lens) -> jax.Array:
        image, lens = _inputs(self, image, lens)
        cfg = self.config
        if not self.undistort:
            return cfg.max_depth * jax.nn.sigmoid(self.logits(image))
        size, fov = cfg.image_size, cfg.fov_deg
        curve = as_lens(lens)
        depth = cfg.max_depth * jax.nn.sigmoid(self.logits(_canvas(cfg, image, curve)))[..., None]  # on the canvas
        # Bilinear with weights that sum to 1 (`cubemap.reproject_coords`): the depth stays in (0, max_depth).
        out = _per_lens(lambda d, c: cubemap.from_cubemap(d, c, image_size=size, fov_deg=fov), depth, curve)
        return out[..., 0]


class SwinUnet(_DepthModel):
    """Swin-Unet on the Cartesian grid (or, with `undistort`, on the partial cubemap): Call (image, lens) → depth."""

    def __init__(self, config: SwinBaselineConfig, *, undistort: bool = False, rngs: nnx.Rngs):
        config.validate()
        self.config, self.undistort = config, undistort
        n, dims, eps = config.num_stages, config.stage_dims(), config.layernorm_eps
        self.encoder = SwinEncoder(config, rngs=rngs)
        self.norm = _layer_norm(dims[-1], eps, rngs)
        # Decoder step j = 1..n-1 works at the resolution of encoder stage s = n-1-j, with that stage's blocks.
        self.expands = nnx.List(
            [PatchExpanding(dims[s + 1], dims[s], factor=2, eps=eps, rngs=rngs) for s in range(n - 2, -1, -1)]
        )
        self.concat_linears = nnx.List([_linear(2 * dims[s], dims[s], rngs=rngs) for s in range(n - 2, -1, -1)])
        self.decoder_stages = nnx.List([_stage_blocks(config, s, deformable=False, rngs=rngs)
                                        for s in range(n - 2, -1, -1)])  # fmt: skip
        self.norm_up = _layer_norm(dims[0], eps, rngs)
        self.final_expand = PatchExpanding(dims[0], dims[0], factor=config.patch_size, eps=eps, rngs=rngs)
        self.head = ResidualHead(config, rngs=rngs)

    def logits(self, image: jax.Array) -> jax.Array:
        inputs, outputs = self.encoder(image)
        x = self.norm(outputs[-1])
        n = self.config.num_stages
        for j in range(1, n):
            x = self.expands[j - 1](x)
            x = self.concat_linears[j - 1](jnp.concatenate([x, inputs[n - 1 - j]], axis=-1))
            for block in self.decoder_stages[j - 1]:
                x = block(x)
        return self.head(self.final_expand(self.norm_up(x)))


class ConvModule(nnx.Module):
    """Conv (no bias) + BatchNorm + ReLU, mmseg's ConvModule. (B, H, W, Cin) → (B, H, W, Cout)."""

    def __init__(self, cin: int, cout: int, kernel: int, *, rngs: nnx.Rngs, momentum: float = 0.9, eps: float = 1e-5):
        self.conv = nnx.Conv(cin, cout, (kernel, kernel), padding="SAME", use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(cout, momentum=momentum, epsilon=eps, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return jax.nn.relu(self.bn(self.conv(x)))


def _adaptive_pool_matrix(size: int, out: int) -> np.ndarray:
    """(out, size) averaging weights of PyTorch's adaptive_avg_pool1d (bins [⌊i·n/o⌋, ⌈(i+1)·n/o⌉))."""
    m = np.zeros((out, size), np.float32)
    for i in range(out):
        lo, hi = (i * size) // out, -(-((i + 1) * size) // out)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


def _resize(x: jax.Array, size: int) -> jax.Array:
    """Bilinear resize of (B, H, W, C) to (B, size, size, C), half-pixel centres (align_corners=False)."""
    if x.shape[1] == size and x.shape[2] == size:
        return x
    return jax.image.resize(x, (x.shape[0], size, size, x.shape[3]), "bilinear", antialias=False)


class UperNet(_DepthModel):
    """A Swin (DAT with `deformable`) encoder with a UPerNet decoder and DarSwin-Unet's depth head; `undistort` as
    for `SwinUnet`. Call (image, lens) → depth (B, S, S).

    UPerNet: the last stage's map through a pyramid pooling module (average pooling to each of `pool_scales`, 1x1
    ConvModule, bilinear back up, concatenated with the map, 3x3 ConvModule); 1x1 lateral ConvModules on the other
    stages, a top-down path adding each upsampled coarser level, a 3x3 ConvModule per level, all levels upsampled to
    the finest and fused by a 3x3 ConvModule. Then a 1x1 conv to embed_dim, bilinear upsampling to the image size
    and the residual head.
    """

    def __init__(self, config: SwinBaselineConfig, *, deformable: bool = False, undistort: bool = False,
                 rngs: nnx.Rngs):  # fmt: skip
        config.validate()
        self.config, self.undistort = config, undistort
        dims, ch, eps = config.stage_dims(), config.uper_channels, config.layernorm_eps
        self.encoder = SwinEncoder(config, deformable=deformable, rngs=rngs)
        self.out_norms = nnx.List([_layer_norm(d, eps, rngs) for d in dims])
        self.pool_scales = tuple(config.pool_scales)
        self.ppm = nnx.List([ConvModule(dims[-1], ch, 1, rngs=rngs) for _ in config.pool_scales])
        self.ppm_bottleneck = ConvModule(dims[-1] + len(config.pool_scales) * ch, ch, 3, rngs=rngs)
        self.laterals = nnx.List([ConvModule(d, ch, 1, rngs=rngs) for d in dims[:-1]])
        self.fpn_convs = nnx.List([ConvModule(ch, ch, 3, rngs=rngs) for _ in dims[:-1]])
        self.fpn_bottleneck = ConvModule(len(dims) * ch, ch, 3, rngs=rngs)
        self.to_head = nnx.Conv(ch, config.embed_dim, (1, 1), rngs=rngs)
        self.head = ResidualHead(config, rngs=rngs)

    def _ppm(self, x: jax.Array) -> jax.Array:
        grid = x.shape[1]
        pooled = [x]
        for scale, conv in zip(self.pool_scales, self.ppm, strict=True):
            matrix = _adaptive_pool_matrix(grid, scale)
            p = jnp.einsum("ih,jw,bhwc->bijc", matrix, matrix, x)
            pooled.append(_resize(conv(p), grid))
        return self.ppm_bottleneck(jnp.concatenate(pooled, axis=-1))

    def logits(self, image: jax.Array) -> jax.Array:
        _, outputs = self.encoder(image)
        feats = [norm(f) for norm, f in zip(self.out_norms, outputs, strict=True)]
        levels = [lat(f) for lat, f in zip(self.laterals, feats[:-1], strict=True)] + [self._ppm(feats[-1])]
        for i in range(len(levels) - 1, 0, -1):  # top-down
            levels[i - 1] = levels[i - 1] + _resize(levels[i], levels[i - 1].shape[1])
        finest = levels[0].shape[1]
        outs = [_resize(conv(lv), finest) for conv, lv in zip(self.fpn_convs, levels[:-1], strict=True)]
        outs.append(_resize(levels[-1], finest))
        x = self.to_head(self.fpn_bottleneck(jnp.concatenate(outs, axis=-1)))
        return self.head(_resize(x, self.config.image_size))


class _DoubleConv(nnx.Module):
    def __init__(self, cin: int, cout: int, config: CnnUnetConfig, *, rngs: nnx.Rngs):
        opts = dict(momentum=config.bn_momentum, eps=config.bn_eps, rngs=rngs)
        self.first = ConvModule(cin, cout, 3, **opts)
        self.second = ConvModule(cout, cout, 3, **opts)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.second(self.first(x))


def _cnn_down(config: CnnUnetConfig, rngs: nnx.Rngs) -> nnx.List:
    w = config.widths
    return nnx.List(
        [_DoubleConv(config.in_chans if i == 0 else w[i - 1], w[i], config, rngs=rngs) for i in range(len(w))]
    )


def _cnn_encode(down: nnx.List, image: jax.Array) -> list[jax.Array]:
    """The U-Net's contracting path: each level's map (2x2 max pooling between levels)."""
    maps, x = [], image
    for i, block in enumerate(down):
        if i:
            x = nnx.max_pool(x, (2, 2), strides=(2, 2))
        x = block(x)
        maps.append(x)
    return maps


class CnnUnet(_DepthModel):
    """The plain U-Net: `widths` levels of two 3x3 ConvModules, 2x2 max pooling between them, 2x2 stride-2 transposed
    convs up, concatenation with the encoder's map of that level, two 3x3 ConvModules, a 1x1 conv to the logits.
    Call (image, lens) → depth (B, S, S); the lens is checked, not used."""

    def __init__(self, config: CnnUnetConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config, self.undistort = config, False
        w = config.widths
        self.down = _cnn_down(config, rngs)
        self.up = nnx.List(
            [nnx.ConvTranspose(w[i + 1], w[i], (2, 2), strides=(2, 2), padding="VALID", rngs=rngs)
             for i in range(len(w) - 2, -1, -1)]
        )  # fmt: skip
        self.up_convs = nnx.List([_DoubleConv(2 * w[i], w[i], config, rngs=rngs) for i in range(len(w) - 2, -1, -1)])
        self.out = nnx.Conv(w[0], 1, (1, 1), rngs=rngs)

    def logits(self, image: jax.Array) -> jax.Array:
        skips = _cnn_encode(self.down, image)
        x = skips[-1]
        for up, block, skip in zip(self.up, self.up_convs, skips[-2::-1], strict=True):
            x = block(jnp.concatenate([up(x), skip], axis=-1))
        return self.out(x)[..., 0]


# ---------------------------------------------------------------------------------------------------------------------
# The classification variants (encoder pre-training, docs/training.md#pre-training)
class _Classifier(nnx.Module):
    """(image, lens) → class logits (B, num_classes): the encoder's last map, pooled over its grid, a linear head."""

    def features(self, image: jax.Array) -> jax.Array:
        raise NotImplementedError

    def __call__(self, image: jax.Array, lens) -> jax.Array:
        image, lens = _inputs(self, image, lens)
        if self.undistort:
            image = _canvas(self.config, image, as_lens(lens))
        return self.head(jnp.mean(self.features(image), axis=(1, 2)))


class SwinClassifier(_Classifier):
    """The Swin (DAT with `deformable`) encoder of `SwinUnet` / `UperNet`, its last stage LayerNorm-ed (the norm of
    `SwinUnet.norm`), mean-pooled, and a linear head; `undistort` classifies the partial cubemap of the fisheye, as
    the undistorting baselines see it. Its `encoder` (and `norm`) load into those models (`models.io`)."""

    def __init__(self, config: SwinBaselineConfig, *, deformable: bool = False, undistort: bool = False,
                 rngs: nnx.Rngs):  # fmt: skip
        config.validate()
        self.config, self.undistort = config, undistort
        dim = config.stage_dims()[-1]
        self.encoder = SwinEncoder(config, deformable=deformable, rngs=rngs)
        self.norm = _layer_norm(dim, config.layernorm_eps, rngs)
        self.head = _linear(dim, config.num_classes, rngs=rngs)

    def features(self, image: jax.Array) -> jax.Array:
        return self.norm(self.encoder(image)[1][-1])


class CnnClassifier(_Classifier):
    """The contracting path of `CnnUnet` (its `down` levels), global average pooling, a linear head."""

    def __init__(self, config: CnnUnetConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config, self.undistort = config, False
        self.down = _cnn_down(config, rngs)
        self.head = nnx.Linear(config.widths[-1], config.num_classes, rngs=rngs)

    def features(self, image: jax.Array) -> jax.Array:
        return _cnn_encode(self.down, image)[-1]
