"""DarSwin-Unet (docs/reference.md#network): polar patch embedding, Swin encoder/decoder, final expansion, k-NN
unprojection, head.

    model = DarSwinUnet(get_config("paper"), rngs=nnx.Rngs(params=0, dropout=1))
    depth = model(image, xi, knn_idx)   # (B, 64, 64, 3) normalised, (B,), (B, 4096, k) int32 → (B, 64, 64) m

ξ and the k-NN table are call inputs (never Python constants), so one compile serves every lens. The lens
enters only through the polar sample grid (`darswin_jax.sampling.sample_polar`) and the k-NN table.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax import autodiff, knn, sampling
from darswin_jax.lens import RadialLens, as_lens, lens_shape
from darswin_jax.models.config import ModelConfig, stage_geometry
from darswin_jax.models.layers import BatchNorm, Dense, LayerNorm, conv_uniform, kaiming_normal
from darswin_jax.models.ops import conv3x3_nobias, expand_norm_mean, relu
from darswin_jax.models.swin import PatchExpanding, PatchMerging, SwinStage

__all__ = [
    "DarSwinEncoder",
    "DarSwinUnet",
    "FinalExpansion",
    "PatchEmbed",
    "ResidualHead",
    "unproject",
]


def _strided_patch_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """Conv, kernel = stride: x (B, H, W, Cin), kernel (kh, kw, Cin, Cout) → (B, H/kh, W/kw, Cout)."""
    b, h, w, cin = x.shape
    kh, kw = kernel.shape[:2]
    x = x.reshape(b, h // kh, kh, w // kw, kw, cin)
    return jnp.einsum("bpaqci,acio->bpqo", x, kernel) + bias


def _strided_patch_conv_transpose(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """Transposed conv with kernel = stride: x (B, H, W, Cin), kernel (kh, kw, Cin, Cout) → (B, H·kh, W·kw, Cout)."""
    b, h, w, _ = x.shape
    kh, kw, _, cout = kernel.shape
    y = jnp.einsum("bpqi,acio->bpaqco", x, kernel) + bias
    return y.reshape(b, h * kh, w * kw, cout)


class PatchEmbed(nnx.Module):
    """Radial patch embedding: two convs kernel = stride on the polar sample image (the config's `patch_kernels`),
    then LayerNorm.

    polar (B, rings, azimuths, Cin) → tokens (B, radius_cuts · azimuth_cuts, C), token index p · azimuth_cuts + q.
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        (kh, kw), (kh2, kw2) = config.patch_kernels
        c, cin = config.embed_dim, config.in_chans
        self.proj1_kernel = nnx.Param(conv_uniform(rngs.params(), (kh, kw, cin, c), cin * kh * kw))
        self.proj1_bias = nnx.Param(conv_uniform(rngs.params(), (c,), cin * kh * kw))
        self.proj2_kernel = nnx.Param(conv_uniform(rngs.params(), (kh2, kw2, c, c), c * kh2 * kw2))
        self.proj2_bias = nnx.Param(conv_uniform(rngs.params(), (c,), c * kh2 * kw2))
        self.norm = LayerNorm(c, eps=config.layernorm_eps)
        self.patch_kernels = config.patch_kernels

    def composite(self) -> tuple[jax.Array, jax.Array]:
        """The two linear convs as one: kernel (kh·kh2·kw·kw2·Cin, C) over a whole patch, bias (C,).

        Patch rows are ordered (radial sub-index kh·a + a1, azimuth sub-index kw·b + b1, channel), where (a1, b1)
        is the offset inside proj1's (kh, kw) kernel and (a, b) inside proj2's (published: 5a + a1, 2b + b1; no
        activation between them, docs/reference.md#network).
        """
        w1, w2 = self.proj1_kernel[...], self.proj2_kernel[...]
        kernel = jnp.einsum("ABim,abmo->aAbBio", w1, w2).reshape(-1, w2.shape[-1])
        bias = self.proj1_bias[...] @ w2.sum((0, 1)) + self.proj2_bias[...]
        return kernel, bias

    def __call__(self, polar: jax.Array) -> jax.Array:
        b, rings, azimuths, cin = polar.shape
        (kh, kw), (kh2, kw2) = self.patch_kernels
        sr, sa = kh * kh2, kw * kw2
        h, w = rings // sr, azimuths // sa
        patches = polar.reshape(b, h, sr, w, sa, cin).transpose(0, 1, 3, 2, 4, 5).reshape(b, h * w, -1)
        kernel, bias = self.composite()
        return self.norm(patches @ kernel + bias)


def _swin_stage(config: ModelConfig, stage: int, *, rngs: nnx.Rngs) -> SwinStage:
    """The Swin stage of encoder stage `stage`'s geometry, depth and drop rates (its mirrored decoder stage is built
    the same way)."""
    return SwinStage(
        stage_geometry(config, stage),
        config.depths[stage],
        mlp_ratio=config.mlp_ratio,
        qkv_bias=config.qkv_bias,
        drop_rates=config.drop_path_rates()[stage],
        layernorm_eps=config.layernorm_eps,
        radius_cuts=config.radius_cuts,
        theta_max=config.theta_max,
        rngs=rngs,
        # None: the platform's choice, made when the stage is traced.
        remat=None if config.remat is None else config.remat_stage(stage),
        remat_index=stage,
        pos_conv=config.pos_conv,
    )


class DarSwinEncoder(nnx.Module):
    """Polar sampling + patch embedding + the Swin encoder stages with azimuth patch merging between them.

    Call (image (B, S, S, Cin), xi (B,)) → (final tokens (B, H·W_last, C_last), skips), where skips[i] is the
    input of encoder stage i (skips[0] = the patch embedding).
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config = config
        self.patch_embed = PatchEmbed(config, rngs=rngs)
        self.stages = nnx.List([_swin_stage(config, i, rngs=rngs) for i in range(config.num_stages)])
        self.merges = nnx.List(
            [
                PatchMerging(
                    stage_geometry(config, i).dim,
                    factor=config.merge_factor,
                    layernorm_eps=config.layernorm_eps,
                    rngs=rngs,
                )
                for i in range(config.num_stages - 1)
            ]
        )

    def sample(self, image: jax.Array, lens) -> jax.Array:
        """The polar sample image (B, rings, azimuths, Cin) of each image under its own lens: ξ (B,) or a
        `lens.RadialLens` batch whose fields have shape (B,)."""
        opts = self.config.grid_options()
        # The XLA gather (not the CPU kernel of `darswin_jax.native`): it fuses into the step and shards with the
        # batch, and the kernel's gain is small beside the forward.
        return jax.vmap(lambda im, x: sampling.sample_polar(im, x, impl="xla", **opts))(image, lens)

    def __call__(self, image: jax.Array, lens, *, polar: jax.Array | None = None, intermediates: dict | None = None):
        """`polar` (B, rings, azimuths, Cin), when given, replaces the samples of `image` (which is then unused)."""
        x = self.patch_embed(self.sample(image, lens) if polar is None else polar)
        if intermediates is not None:
            intermediates["after_patch_embed"] = x
        skips = []
        for i, stage in enumerate(self.stages):
            skips.append(x)
            x = stage(x)
            if i < len(self.merges):
                x = self.merges[i](x)
            if intermediates is not None:
                intermediates[f"encoder_stage{i}"] = x
        return x, skips


def unproject(features: jax.Array, table: jax.Array) -> jax.Array:
    """k-NN unprojection: features (B, N, C), table (B, P, k) int32 flat sample indices → (B, P, C), uniform mean.

    Out-of-range indices are clipped (the model validates the table shape, not its values, under jit).
    """
    table = jnp.clip(table, 0, features.shape[1] - 1)
    return jax.vmap(knn.unproject, in_axes=(0, 0))(features, table)


_CHUNK_ROWS = 16384  # rows of (pair, C) work per chunk of the fused expansion: ~6 MB per array at C = 96


class FinalExpansion(nnx.Module):
    """Two transposed convs kernel = stride (tokens → polar samples), then LayerNorm, then the k-NN. They mirror the
    patch embedding: the first (n) has its second conv's kernel (kh2, kw2), the second (m) its first (kh, kw).

    Each sample (i, k) is an affine function of its token (i // sr, k // sa), sr = kh·kh2, sa = kw·kw2: the first
    conv's output at kernel position ((i//kh)%kh2, (k//kw)%kw2), times W_m[i%kh, k%kw], plus the bias (published
    kh = kh2 = 5, kw = kw2 = 2). `fused` computes only the samples the k-NN
    table gathers; `full` builds the whole (B, 400, 256, C) tensor as the published model does. Both give the
    same (B, P, C) result.
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        (kh, kw), (kh2, kw2) = config.patch_kernels
        c = config.embed_dim
        self.config = config
        self.n_kernel = nnx.Param(conv_uniform(rngs.params(), (kh2, kw2, c, c), c * kh2 * kw2))
        self.n_bias = nnx.Param(conv_uniform(rngs.params(), (c,), c * kh2 * kw2))
        self.m_kernel = nnx.Param(conv_uniform(rngs.params(), (kh, kw, c, c), c * kh * kw))
        self.m_bias = nnx.Param(conv_uniform(rngs.params(), (c,), c * kh * kw))
        self.norm = LayerNorm(c, eps=config.layernorm_eps)

    def full_samples(self, tokens: jax.Array) -> jax.Array:
        """tokens (B, H·W, C) → every sample after the LayerNorm, (B, rings · azimuths, C)."""
        cfg = self.config
        b, _, c = tokens.shape
        x = tokens.reshape(b, cfg.radius_cuts, cfg.azimuth_cuts, c)
        x = _strided_patch_conv_transpose(x, self.n_kernel[...], self.n_bias[...])
        x = _strided_patch_conv_transpose(x, self.m_kernel[...], self.m_bias[...])
        return self.norm(x.reshape(b, -1, c))

    def full(self, tokens: jax.Array, table: jax.Array) -> jax.Array:
        return unproject(self.full_samples(tokens), table)

    def fused(self, tokens: jax.Array, table: jax.Array) -> jax.Array:
        """Only the gathered samples: tokens (B, H·W, C), table (B, P, k) → (B, P, C).

        Two steps, as the two transposed convs: every token's kh2·kw2 first-conv outputs (one plain matmul, cheap),
        then for each gathered (pixel, neighbour) pair its second-conv output from the right one of them. The pairs
        are grouped by the second conv's kernel position (kh·kw groups, each padded to whole tiles), one matmul per
        tile: few, large tiles (XLA:CPU runs a batch of small matmuls far below its matmul rate). The second step,
        LayerNorm and k-NN mean run in chunks of tiles (`expand_norm_mean`), so neither pass holds the
        (pairs, C) arrays whole.
        """
        cfg = self.config
        b, length, c = tokens.shape
        _, pixels, k = table.shape
        ((kh, kw), (kh2, kw2)), (sub_r, sub_a) = cfg.patch_kernels, cfg.samples_per_patch
        num_az = cfg.azimuth_cuts * sub_a
        groups = kh * kw  # kernel positions of the second conv (m)
        first_outputs = kh2 * kw2  # of the first conv (n), per token
        count = b * pixels * k
        # Tiles of at most fused_tile rows, smaller for small batches so that padding stays a minor part.
        tile = max(8, min(cfg.speed_option("fused_tile"), 1 << max(0, (count // (4 * groups)).bit_length() - 1)))
        bound = -(-count // tile) + groups  # static bound on sum(ceil(size / tile))
        num_chunks = -(-bound // max(1, _CHUNK_ROWS // tile))
        per_chunk = -(-bound // num_chunks)
        num_tiles = num_chunks * per_chunk

        n = jnp.clip(table.reshape(-1), 0, cfg.radius_cuts * sub_r * num_az - 1)
        ring, az = n // num_az, n % num_az
        token = (ring // sub_r) * cfg.azimuth_cuts + az // sub_a
        token = token + (jnp.arange(b, dtype=n.dtype) * length).repeat(pixels * k)
        # Radial sub-index kh·a + a2 and azimuth sub-index kw·b + b2: (a, b) the first conv's kernel position,
        # (a2, b2) the second's.
        sub_i, sub_k = ring % sub_r, az % sub_a
        mid = token * first_outputs + (sub_i // kh) * kw2 + sub_k // kw  # row of the first conv's output
        group = (sub_i % kh) * kw + sub_k % kw

        # Group the pairs by the second conv's position, in pair order within a group (a running count per group,
        # cheaper than a sort of the 10-valued ids: docs/performance.md#final-expansion); each group is padded to
        # whole tiles.
        # An associative scan, not jnp.cumsum, whose reduce-window the SPMD partitioner runs as an O(n²) sum on a
        # sharded batch (docs/performance.md#data-parallel-step).
        onehot = (group[:, None] == jnp.arange(groups, dtype=group.dtype)).astype(jnp.int32)
        counts = jax.lax.associative_scan(jnp.add, onehot, axis=0)
        rank = jnp.take_along_axis(counts, group[:, None], axis=1)[:, 0] - 1  # the pair's place in its group
        group_tiles = (counts[-1] + tile - 1) // tile
        tile_end = jnp.cumsum(group_tiles)
        row_of_pair = ((tile_end - group_tiles) * tile)[group] + rank
        tile_group = jnp.minimum(jnp.searchsorted(tile_end, jnp.arange(num_tiles), side="right"), groups - 1)
        row_mid = jnp.zeros((num_tiles * tile,), mid.dtype).at[row_of_pair].set(mid)
        # The output pixel of every row; padding rows point one past the last pixel (dropped / read as zero).
        pair_pixel = jnp.arange(count, dtype=group.dtype) // k
        row_pixel = jnp.full((num_tiles * tile,), b * pixels, group.dtype).at[row_of_pair].set(pair_pixel)

        wn = jnp.moveaxis(self.n_kernel[...], 2, 0).reshape(c, first_outputs * c)  # [C, (a, b, C)]
        first = (tokens.reshape(b * length, c) @ wn).reshape(b * length * first_outputs, c) + self.n_bias[...]
        out = expand_norm_mean(
            first, self.m_kernel[...].reshape(groups, c, c), self.m_bias[...], self.norm.scale[...],
            self.norm.bias[...], row_mid.reshape(num_chunks, per_chunk, tile),
            tile_group.reshape(num_chunks, per_chunk), row_pixel.reshape(num_chunks, per_chunk, tile),
            b * pixels, k, self.norm.eps,
        )  # fmt: skip
        return out.reshape(b, pixels, c)

    def __call__(self, tokens: jax.Array, table: jax.Array) -> jax.Array:
        return self.fused(tokens, table) if self.config.speed_option("fused_expansion") else self.full(tokens, table)


def _conv3x3(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    return conv3x3_nobias(x, kernel) + bias


class ResidualHead(nnx.Module):
    """The published head (UDnCNN, D = 2): h = ReLU(conv0 x); h = ReLU(BN0(conv1 h)); h = ReLU(BN1(conv2 h));
    y = x + conv3 h; logits = conv1x1(y) (no bias). x (B, S, S, C) → logits (B, S, S).

    The convs are 3x3 (padding 1) as published, or 1x1 with `head_kernel=1` (the same head pixel by pixel)."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        c, k = config.embed_dim, config.head_kernel
        for i in range(4):
            init = kaiming_normal if i < 3 else conv_uniform
            setattr(self, f"conv{i}_kernel", nnx.Param(init(rngs.params(), (k, k, c, c), k * k * c)))
            setattr(self, f"conv{i}_bias", nnx.Param(conv_uniform(rngs.params(), (c,), k * k * c)))
        bn = dict(eps=config.head_bn_eps, momentum=config.head_bn_momentum, init_scale=config.head_bn_init_scale)
        self.bn0 = BatchNorm(c, **bn)
        self.bn1 = BatchNorm(c, **bn)
        self.final = nnx.Param(conv_uniform(rngs.params(), (c, 1), c))

    def _conv(self, x: jax.Array, i: int) -> jax.Array:
        kernel, bias = getattr(self, f"conv{i}_kernel")[...], getattr(self, f"conv{i}_bias")[...]
        if kernel.shape[0] == 1:
            return x @ kernel[0, 0] + bias
        return _conv3x3(x, kernel, bias)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x (B, S, S, C) features."""
        h = relu(self._conv(x, 0))
        h = self.bn0(self._conv(h, 1), relu=True)
        h = self.bn1(self._conv(h, 2), relu=True)
        y = x + self._conv(h, 3)
        return (y @ self.final[...])[..., 0]


class DarSwinUnet(nnx.Module):
    """The published DarSwin-Unet. Call (image, lens, knn_idx) → depth (B, S, S) in (0, max_depth) metres.

    image (B, S, S, Cin) float32 normalised, xi (B,) float (the unified lens per image) or any `lens.RadialLens`
    batch with fields of shape (B,) (a traced input: one compilation serves every lens of a family), or one lens
    without parameters (`lens.Equidistant()`, `Equisolid()`, `Stereographic()`) for every image, knn_idx
    (B, S², k) int32 flat sample indices (ring · azimuths + azimuth) of the same lenses. `.train()` / `.eval()` switch
    drop path and BatchNorm.
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        config.validate()
        if config.num_stages < 2:  # the decoder's first layer expands the bottleneck to the stage above it
            raise ValueError(
                f"DarSwinUnet: depths {config.depths} has {config.num_stages} stage; the encoder-decoder needs at "
                "least 2 (the classifier takes one)"
            )
        self.config = config
        self.encoder = DarSwinEncoder(config, rngs=rngs)
        n = config.num_stages
        geos = [stage_geometry(config, i) for i in range(n)]
        eps = config.layernorm_eps
        self.norm = LayerNorm(geos[-1].dim, eps=eps)
        # Decoder step j = 1..n-1 works at the resolution of encoder stage s = n-1-j.
        self.expands = nnx.List(
            [PatchExpanding(geos[n - 1 - j].dim, factor=config.merge_factor, layernorm_eps=eps, rngs=rngs)
             for j in range(n - 1)]
        )  # fmt: skip
        self.concat_linears = nnx.List(
            [Dense(2 * geos[n - 1 - j].dim, geos[n - 1 - j].dim, use_bias=True, rngs=rngs) for j in range(1, n)]
        )
        self.decoder_stages = nnx.List(
            [
                _swin_stage(config, n - 1 - j, rngs=rngs)  # the geometry of encoder stage n - 1 - j
                for j in range(1, n)
            ]
        )
        self.norm_up = LayerNorm(config.embed_dim, eps=eps)
        self.expansion = FinalExpansion(config, rngs=rngs)
        self.head = ResidualHead(config, rngs=rngs)

    def _check_inputs(self, image, lens, knn_idx) -> None:
        cfg = self.config
        size = cfg.image_size
        if image.ndim != 4 or image.shape[1:] != (size, size, cfg.in_chans):
            raise ValueError(
                f"DarSwinUnet: image must have shape (B, {size}, {size}, {cfg.in_chans}), got {tuple(image.shape)}"
            )
        batch = image.shape[0]
        # A lens without parameters (Equidistant(), ...) has no batch axis: it is every image's lens.
        fixed = isinstance(lens, RadialLens) and not dataclasses.fields(lens)
        if lens_shape(lens) != (batch,) and not fixed:
            raise ValueError(
                f"DarSwinUnet: the lens must have shape ({batch},) (or be a lens batch of that shape), "
                f"got {lens_shape(lens)}"
            )
        if knn_idx.ndim != 3 or knn_idx.shape[:2] != (batch, size * size) or knn_idx.shape[2] < 1:
            raise ValueError(
                f"DarSwinUnet: knn_idx must have shape ({batch}, {size * size}, k), got {tuple(knn_idx.shape)}"
            )
        if not jnp.issubdtype(knn_idx.dtype, jnp.integer):
            raise ValueError(f"DarSwinUnet: knn_idx must be an integer array, got dtype {knn_idx.dtype}")
        # Values can only be checked outside jit (traced values are clipped into range by the gathers).
        if not isinstance(knn_idx, jax.core.Tracer):
            num_samples = cfg.radius_cuts * cfg.samples_per_patch[0] * cfg.azimuth_cuts * cfg.samples_per_patch[1]
            values = np.asarray(knn_idx)
            lo, hi = int(values.min()), int(values.max())
            if lo < 0 or hi >= num_samples:
                raise ValueError(
                    f"DarSwinUnet: knn_idx values must be flat sample indices in [0, {num_samples}), got [{lo}, {hi}]"
                )
        as_lens(lens).check(cfg.fov_deg)

    def decode(self, x: jax.Array, skips: list[jax.Array], *, intermediates: dict | None = None) -> jax.Array:
        """Bottleneck tokens (B, H·W_last, C_last) and encoder skips → decoder tokens (B, H·W_0, C) after norm_up."""
        n = self.config.num_stages
        x = self.expands[0](x)
        if intermediates is not None:
            intermediates["decoder_stage0"] = x
        for j in range(1, n):
            x = self.concat_linears[j - 1](jnp.concatenate([x, skips[n - 1 - j]], axis=-1))
            if intermediates is not None:
                intermediates[f"decoder_concat_linear{j}"] = x
            x = self.decoder_stages[j - 1](x)
            if j < n - 1:
                x = self.expands[j](x)
            if intermediates is not None:
                intermediates[f"decoder_stage{j}"] = x
        x = self.norm_up(x)
        if intermediates is not None:
            intermediates["decoder_output"] = x
        return x

    def __call__(self, image: jax.Array, lens, knn_idx: jax.Array, *, intermediates: dict | None = None) -> jax.Array:
        image, knn_idx = jnp.asarray(image), jnp.asarray(knn_idx)
        lens = lens if isinstance(lens, RadialLens) else jnp.asarray(lens)
        self._check_inputs(image, lens, knn_idx)
        with autodiff.for_config(self.config.speed_option("hand_vjp")):
            return self._forward(image, lens, knn_idx, intermediates)

    def from_polar(self, polar: jax.Array, lens, knn_idx: jax.Array) -> jax.Array:
        """Depth from given polar samples (B, rings, azimuths, Cin) instead of an image's own: the encoder reads
        `polar`, the k-NN table `knn_idx` places its features on the pixels. With the samples of one lens and the
        table of another, this separates what the encoder sees from how the decoder lays it out (used by
        `darswin_jax.experiments.xi_zero`)."""
        polar, knn_idx = jnp.asarray(polar), jnp.asarray(knn_idx)
        lens = lens if isinstance(lens, RadialLens) else jnp.asarray(lens)
        size, cin = self.config.image_size, self.config.in_chans
        placeholder = jnp.zeros((polar.shape[0], size, size, cin), polar.dtype)
        self._check_inputs(placeholder, lens, knn_idx)
        cfg = self.config
        rings, azimuths = sampling.grid_sizes(cfg.radius_cuts, cfg.azimuth_cuts, cfg.samples_per_patch)
        if polar.shape[1:] != (rings, azimuths, cin):
            raise ValueError(
                f"DarSwinUnet.from_polar: polar must have shape (B, {rings}, {azimuths}, {cin}), got {polar.shape}"
            )
        with autodiff.for_config(self.config.speed_option("hand_vjp")):
            return self._forward(placeholder, lens, knn_idx, None, polar=polar)

    def _forward(self, image, lens, knn_idx, intermediates, polar=None):
        x, skips = self.encoder(image, lens, polar=polar, intermediates=intermediates)
        x = self.norm(x)
        if intermediates is not None:
            intermediates["bottleneck"] = x
        x = self.decode(x, skips, intermediates=intermediates)
        feats = self.expansion(x, knn_idx)  # [B, S², C]
        size = self.config.image_size
        feats = feats.reshape(feats.shape[0], size, size, -1)
        if intermediates is not None:
            intermediates["after_knn"] = feats
        logits = self.head(feats)
        if intermediates is not None:
            intermediates["logits"] = logits
        return self.config.max_depth * jax.nn.sigmoid(logits)


def count_params(model: nnx.Module) -> int:
    """Number of trainable scalars (nnx.Param) of a model."""
    return sum(math.prod(v.shape) for v in jax.tree.leaves(nnx.state(model, nnx.Param)))
