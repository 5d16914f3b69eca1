"""Model configurations: the published DarSwin-Unet ("paper", docs/reference.md#network), small variants for CPU.

Every field can be overridden: ``get_config("small", embed_dim=48, depths=(2, 2, 4, 2))``. The stage geometry
(token grid, window, shift, relative-bias table sizes) is derived here once, so that the modules, the weight
converter and the tests share one definition.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

from darswin_jax import backend, lens, sampling

__all__ = [
    "CONFIGS",
    "CONV_CENTRES",
    "ODD_BLOCKS",
    "SHIFT_RULES",
    "UNPROJECTIONS",
    "ModelConfig",
    "StageGeometry",
    "get_config",
    "stage_geometry",
]

SHIFT_RULES = ("published", "half")
ODD_BLOCKS = ("shifted", "ray")
CONV_CENTRES = ("zero", "across")
UNPROJECTIONS = ("knn", "cell")


def drop_path_schedule(rate: float, depths: tuple[int, ...]) -> tuple[tuple[float, ...], ...]:
    """Per-stage tuples of per-block stochastic-depth rates: linspace(0, rate, sum(depths)) split by stage (timm's
    convention, shared by DarSwin-Unet and the Swin baselines)."""
    total = sum(depths)
    rates = [rate * i / (total - 1) if total > 1 else 0.0 for i in range(total)]
    out, start = [], 0
    for d in depths:
        out.append(tuple(rates[start : start + d]))
        start += d
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of DarSwin-Unet (defaults: the published model "exp1_64", docs/reference.md#network)."""

    embed_dim: int = 96
    depths: tuple[int, ...] = (2, 2, 18, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    # Stochastic depth, linearly from 0 over the encoder blocks; the decoder reuses the encoder's per-stage rates.
    drop_path_rate: float = 0.2
    layernorm_eps: float = 1e-5
    # Configured attention window (radial, azimuth) tokens; rewritten per stage to hold the same token count.
    window_size: tuple[int, int] = (1, 16)
    # Polar tokens: radius_cuts x azimuth_cuts, each from two strided convs (kernel = stride): the first with
    # patch_kernel (radial, azimuth), the second with patch_kernel2 (None: patch_kernel again, as published).
    # Samples per patch are their products per axis (`samples_per_patch`): (5, 2) twice is the published 25 x 4;
    # patch_kernel (4, 2) with patch_kernel2 (2, 2) gives 8 x 4, (2, 2) twice 4 x 4 (the paper's table 1).
    radius_cuts: int = 16
    azimuth_cuts: int = 64
    patch_kernel: tuple[int, int] = (5, 2)
    patch_kernel2: tuple[int, int] | None = None
    # Cyclic shift of the odd blocks: "published" (the authors' rule, which reads the configured window) or "half"
    # (Swin's half of each stage's effective window, so shifted windows straddle the unshifted ones on both axes).
    shift_rule: str = "published"
    # The azimuth axis is periodic (φ = 0 and φ = 2π are one ray), but the published shifted windows mask attention
    # across the seam at φ = 0 as Swin does at an image border. True: the azimuth shift is a plain roll, tokens on
    # both sides of the seam attend to each other (the radial axis keeps its mask). Off in the published model.
    circular_azimuth: bool = False
    # What the odd block of a stage with windows one ring high attends over: "shifted" (published: its ring windows
    # cyclically shifted) or "ray" (every token of its ray, centre to rim, with the radial bias over ring offsets).
    # The published grid mixes rings only after two merges, when a token is a quarter of the image wide; rays are
    # lens-invariant like rings, and a ring block then a ray block reach every token of the stage. A ray holds
    # radius_cuts tokens, so window_size[1] must equal radius_cuts. Stages with taller windows keep shifted ones.
    odd_blocks: str = "shifted"
    # Stages whose attention window is their whole token grid, unshifted: every token of the stage attends to every
    # other (published: none). At stage 2 of the default grid (16 rings x 4 azimuths) that lets the image centre
    # see the rim before the last merge folds each ring into one token.
    global_stages: tuple[int, ...] = ()
    # A learned absolute position embedding per token (Swin's `ape`; off in the published model).
    abs_pos_embed: bool = False
    # Activation between the patch embedding's two strided convs: "none" (published: one linear map per patch),
    # "gelu" (a nonlinear embedding of each patch's sub-patches) or "conv" (GELU, a 3x3 conv on the grid of the
    # first conv's outputs, circular in azimuth, GELU: a convolutional stem in the lens-invariant polar grid).
    patch_embed_act: str = "none"
    # A depthwise 3x3 convolution on the token grid at the start of every stage, added to its input (a CPVT-style
    # position encoding generator: local radial and azimuth mixing, and position from the zero-padded centre and
    # rim; the azimuth wraps around). Off in the published model.
    pos_conv: bool = False
    # A depthwise 3x3 convolution on the token grid inside every block's MLP, after its first linear layer and added
    # to it (PVTv2's convolutional feed-forward; same padding as pos_conv): local 2-D mixing in every block, where
    # pos_conv mixes once per stage. Off in the published model.
    mlp_conv: bool = False
    # What those two token-grid convs see inward of the innermost ring: "zero" (padding) or "across" (the innermost
    # ring half a turn round, the tokens that lie just across the image centre: radius −r at azimuth φ is radius r
    # at φ + π). The rim is zero-padded either way.
    conv_centre: str = "zero"
    # Token count merged into one by patch merging (and produced by expanding), along the azimuth.
    merge_factor: int = 4
    image_size: int = 64
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    spacing: str = "g"
    # Give the head the input image beside the unprojected features (its first conv sees C + in_chans channels): a
    # full-resolution skip the published model does not have.
    head_image: bool = False
    # Give the head each pixel's viewing ray (the unit vector of the samples its unprojection averages): where in
    # the image a pixel is, which relative-only attention cannot see (the floor is below, the ceiling above). A
    # function of the ray, not of the pixel, so the same for the same ray under every lens.
    head_ray: bool = False
    # Spatial size of the head's convolutions: 3 (published) or 1 (a per-pixel MLP on the k-NN features). The head
    # is the one operation on the Cartesian pixel grid: with 1 a pixel's depth depends only on the features of the
    # samples nearest to it, so two lenses that see the same ray give it the same depth (docs/training.md).
    head_kernel: int = 3
    # Which samples a pixel's feature averages: "knn" (published: its 4 nearest samples in the image) or "cell" (the
    # 2 x 2 samples of the polar cell its ray falls in, `knn.cell_table`: the same mix for the same ray under
    # every lens).
    unproject: str = "knn"
    # Output depth = max_depth * sigmoid(logits).
    max_depth: float = 8.0
    # The published head BatchNorms use eps = embed_dim and weight init 1.25·sqrt(C) (a bug its checkpoints depend
    # on; the converter sets them). Our own default is the usual eps with unit weight init.
    head_bn_eps: float = 1e-5
    head_bn_init_scale: float = 1.0
    head_bn_momentum: float = 0.1  # PyTorch convention: running = (1 - m)·running + m·batch
    # The four speed fields below change no result. None (their default): the choice of the platform the model is
    # traced for (`darswin_jax.backend.DEFAULTS`; on CPU True, 2048, (0,), True); `speed_option` reads them.
    # Compute the final expansion only at the samples the k-NN gathers (exactly equal to the full expansion).
    fused_expansion: bool | None = None
    # Rows per tile of the fused expansion's grouped matmul.
    fused_tile: int | None = None
    # Swin stages whose block activations are recomputed in the backward pass instead of kept: True (all), False
    # (none) or encoder stage indices (each with its mirrored decoder stage). The CPU's choice, (0,), recomputes
    # stage 0 (and the last decoder stage), the widest token grid: for the paper model at batch 8, 120 MB less
    # step memory at no measurable cost in step time.
    remat: bool | tuple[int, ...] | None = None
    # Differentiate with the hand-written backward rules (True) or with plain autodiff of the same forward (False,
    # `darswin_jax.autodiff`): the same gradients to float rounding, a check on the rules and a GPU fallback.
    hand_vjp: bool | None = None
    # Classification variant only.
    num_classes: int = 200

    @property
    def num_stages(self) -> int:
        return len(self.depths)

    @property
    def patch_kernels(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """The kernels (radial, azimuth) of the patch embedding's first and second conv (the final expansion's
        two transposed convs mirror them: the second kernel first)."""
        return self.patch_kernel, self.patch_kernel if self.patch_kernel2 is None else self.patch_kernel2

    @property
    def samples_per_patch(self) -> tuple[int, int]:
        """Polar samples per token (radial, azimuth): the two kernels' product per axis."""
        (r1, a1), (r2, a2) = self.patch_kernels
        return (r1 * r2, a1 * a2)

    @property
    def theta_max(self) -> float:
        return math.radians(self.fov_deg) / 2

    def stage_dims(self) -> tuple[int, ...]:
        return tuple(self.embed_dim * 2**i for i in range(self.num_stages))

    def drop_path_rates(self) -> tuple[tuple[float, ...], ...]:
        return drop_path_schedule(self.drop_path_rate, self.depths)

    def speed_option(self, name: str):
        """Speed field `name` (`backend.MODEL_FIELDS`): the config's value, or where it is None the choice of the
        platform traced for now (`darswin_jax.backend`)."""
        if name not in backend.MODEL_FIELDS:
            raise ValueError(f"{name!r} is not a speed field; they are {backend.MODEL_FIELDS}")
        value = getattr(self, name)
        return backend.choice(name) if value is None else value

    def remat_stage(self, stage: int) -> bool:
        """Whether encoder stage `stage` (and the decoder stage of the same geometry) recomputes its activations
        (with remat None: on the platform traced for now)."""
        return backend.remat_stage(self.remat, stage)

    def grid_options(self) -> dict:
        """Keyword options of `darswin_jax.sampling.polar_grid` / `sample_polar` for this model."""
        return dict(
            spacing=self.spacing,
            radius_cuts=self.radius_cuts,
            azimuth_cuts=self.azimuth_cuts,
            samples_per_patch=self.samples_per_patch,
            fov_deg=self.fov_deg,
        )

    def validate(self) -> ModelConfig:
        n = self.num_stages
        if n < 1:
            raise ValueError("ModelConfig.depths must name at least one stage")
        if len(self.num_heads) != n:
            raise ValueError(f"ModelConfig: depths has {n} stages but num_heads has {len(self.num_heads)}")
        for i, d in enumerate(self.depths):
            if d < 2 or d % 2:
                raise ValueError(
                    f"ModelConfig.depths[{i}] = {d}: every stage needs an even number of blocks "
                    "(unshifted/shifted pairs)"
                )
        for i, (c, h) in enumerate(zip(self.stage_dims(), self.num_heads, strict=True)):
            if h < 1 or c % h:
                raise ValueError(f"ModelConfig: stage {i} has {c} channels, not divisible by num_heads[{i}] = {h}")
        if self.embed_dim < 2 or self.embed_dim % 2:
            raise ValueError(f"ModelConfig.embed_dim must be even and >= 2, got {self.embed_dim}")
        for name in ("patch_kernel", "patch_kernel2"):
            kernel = getattr(self, name)
            if name == "patch_kernel2" and kernel is None:
                continue
            if not (
                isinstance(kernel, tuple)
                and len(kernel) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in kernel)
            ):
                raise ValueError(
                    f"ModelConfig.{name} must be two positive ints (radial, azimuth)"
                    + (" or None" if name == "patch_kernel2" else "")
                    + f", got {kernel!r}"
                )
        if not (
            isinstance(self.global_stages, tuple)
            and all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in self.global_stages)
        ):
            raise ValueError(
                f"ModelConfig.global_stages must be a tuple of stage indices in [0, {n}), got {self.global_stages!r}"
            )
        if self.azimuth_cuts % (self.merge_factor ** (n - 1)):
            raise ValueError(
                f"ModelConfig: azimuth_cuts={self.azimuth_cuts} must be divisible by "
                f"merge_factor**(stages-1) = {self.merge_factor ** (n - 1)}"
            )
        wr, wa = self.window_size
        if wr < 1 or wa < 1 or self.radius_cuts % wr or self.azimuth_cuts % wa:
            raise ValueError(
                f"ModelConfig.window_size={self.window_size} must divide the token grid "
                f"({self.radius_cuts}, {self.azimuth_cuts})"
            )
        for geo in (stage_geometry(self, i) for i in range(n)):
            if self.radius_cuts % geo.window[0] or geo.grid[1] % geo.window[1]:
                raise ValueError(f"ModelConfig: window {geo.window} does not tile the stage grid {geo.grid}")
        if not 0.0 <= self.drop_path_rate < 1.0:
            raise ValueError(f"ModelConfig.drop_path_rate must be in [0, 1), got {self.drop_path_rate}")
        if (
            self.remat is not None
            and not isinstance(self.remat, bool)
            and not (isinstance(self.remat, tuple) and all(isinstance(i, int) and 0 <= i < n for i in self.remat))
        ):
            raise ValueError(
                f"ModelConfig.remat must be True, False, None or a tuple of stage indices in [0, {n}), "
                f"got {self.remat!r}"
            )
        if self.patch_embed_act not in ("none", "gelu", "conv"):
            raise ValueError(
                f"ModelConfig.patch_embed_act must be 'none', 'gelu' or 'conv', got {self.patch_embed_act!r}"
            )
        if self.spacing not in sampling.SPACINGS:
            raise ValueError(f"ModelConfig.spacing must be one of {sampling.SPACINGS}, got {self.spacing!r}")
        if self.shift_rule not in SHIFT_RULES:
            raise ValueError(f"ModelConfig.shift_rule must be one of {SHIFT_RULES}, got {self.shift_rule!r}")
        if self.odd_blocks not in ODD_BLOCKS:
            raise ValueError(f"ModelConfig.odd_blocks must be one of {ODD_BLOCKS}, got {self.odd_blocks!r}")
        if self.odd_blocks == "ray" and self.window_size[1] != self.radius_cuts:
            raise ValueError(
                f"ModelConfig.odd_blocks='ray' needs window_size[1] == radius_cuts (a ray window holds as many tokens "
                f"as a ring window), got window_size={self.window_size} and radius_cuts={self.radius_cuts}"
            )
        if self.unproject not in UNPROJECTIONS:
            raise ValueError(f"ModelConfig.unproject must be one of {UNPROJECTIONS}, got {self.unproject!r}")
        for name in ("head_ray", "circular_azimuth", "pos_conv", "mlp_conv"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"ModelConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if self.conv_centre not in CONV_CENTRES:
            raise ValueError(f"ModelConfig.conv_centre must be one of {CONV_CENTRES}, got {self.conv_centre!r}")
        if self.head_kernel not in (1, 3):
            raise ValueError(f"ModelConfig.head_kernel must be 1 or 3, got {self.head_kernel!r}")
        if self.fused_tile is not None and self.fused_tile < 1:
            raise ValueError(f"ModelConfig.fused_tile must be >= 1, got {self.fused_tile}")
        return self


class StageGeometry(NamedTuple):
    """Static layout of one Swin stage (the same for the encoder stage and its mirrored decoder stage)."""

    grid: tuple[int, int]  # token grid (radial, azimuth)
    dim: int
    heads: int
    window: tuple[int, int]  # effective window (radial, azimuth); always window_size[0]*window_size[1] tokens
    shift: tuple[int, int]  # cyclic shift of the odd blocks
    rows_azimuth: int  # rows of the azimuth bias tables a_p, b_p
    rows_radial: int  # rows of the radial bias tables a_r, b_r
    circular_azimuth: bool = False  # no shifted-window mask across the azimuth seam (ModelConfig.circular_azimuth)
    ray_odd: bool = False  # odd blocks attend along rays, window (H, 1), unshifted (ModelConfig.odd_blocks)


def stage_geometry(config: ModelConfig, stage: int) -> StageGeometry:
    """Token grid, window, shift and bias-table sizes of encoder stage `stage` (docs/reference.md#network)."""
    height = config.radius_cuts
    width = config.azimuth_cuts // config.merge_factor**stage
    wr, wa = config.window_size
    if width < wa:  # the window keeps its token count: (wr·s, wa/s) with s = wa / width
        scale = wa // width
        window = (wr * scale, wa // scale)
    else:
        window = (wr, wa)
    if stage in config.global_stages:  # one window, nothing to shift
        window, shift = (height, width), (0, 0)
    elif config.shift_rule == "half":
        shift = (max(1, window[0] // 2), max(1, window[1] // 2))
    else:  # the published rule reads the configured (unadjusted) window
        shift = (wr, wa // 4) if width >= 4 else (wa // 4, wr)
    rows_azimuth = window[1] if (height, width) == window else 2 * window[1] - 1
    ray_odd = config.odd_blocks == "ray" and window == (1, height)
    rows_radial = 2 * (height if ray_odd else window[0]) - 1
    return StageGeometry(
        grid=(height, width),
        dim=config.embed_dim * 2**stage,
        heads=config.num_heads[stage],
        window=window,
        shift=shift,
        rows_azimuth=rows_azimuth,
        rows_radial=rows_radial,
        circular_azimuth=config.circular_azimuth,
        ray_odd=ray_odd,
    )


CONFIGS: dict[str, ModelConfig] = {
    # docs/reference.md#network, the published exp1_64 model: 84,406,272 parameters.
    "paper": ModelConfig(),
    # The golden model_small.npz sizes (C = 32, 2 blocks per stage, head dim 32).
    "small": ModelConfig(embed_dim=32, depths=(2, 2, 2, 2), num_heads=(1, 2, 4, 8), drop_path_rate=0.1),
    # Smallest useful network for tests and smoke runs.
    "tiny": ModelConfig(embed_dim=16, depths=(2, 2, 2, 2), num_heads=(1, 1, 2, 4), drop_path_rate=0.1),
}
# The shipped model (train.py's default, docs/training.md#the-default-recipe): tiny's size with a decoder that is
# lens-invariant by construction (a per-pixel head over the polar cell of each pixel's ray) and a token-grid
# convolution per stage.
CONFIGS["default"] = dataclasses.replace(CONFIGS["tiny"], head_kernel=1, unproject="cell", pos_conv=True)


def get_config(name: str = "default", **overrides) -> ModelConfig:
    """The named configuration ("default", "tiny", "small", "paper") with any field overridden; validated."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model config {name!r}; choose one of {sorted(CONFIGS)}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown ModelConfig field(s) {unknown}; known fields: {sorted(fields)}")
    stages = overrides.get("global_stages")
    if isinstance(stages, int) and not isinstance(stages, bool):  # `--set global_stages=2`
        overrides["global_stages"] = (stages,)
    for key in ("depths", "num_heads", "window_size", "patch_kernel", "patch_kernel2", "global_stages"):
        if overrides.get(key) is not None and isinstance(overrides[key], (list, tuple)):
            overrides[key] = tuple(int(v) for v in overrides[key])
    if isinstance(overrides.get("remat"), list):  # from JSON
        overrides["remat"] = tuple(overrides["remat"])
    return dataclasses.replace(CONFIGS[name], **overrides).validate()
