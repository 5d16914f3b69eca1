"""Model configurations: the published DarSwin-Unet ("paper", docs/reference.md#network), the shipped model
("default") and small sizes for CPU ("tiny", "small").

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
    "REMOVED_FIELDS",
    "UNPROJECTIONS",
    "ModelConfig",
    "StageGeometry",
    "get_config",
    "stage_geometry",
]

UNPROJECTIONS = ("knn", "cell")
# The commit that last has the removed fields below.
REMOVED_AT = "a41ef73"
# ModelConfig fields that measured level or worse (docs/training.md) and were removed, with their old defaults: a
# run's overrides may still carry one at that default (`models.io.model_config` drops it), any other value is refused.
REMOVED_FIELDS: dict[str, object] = {
    "shift_rule": "published",
    "circular_azimuth": False,
    "odd_blocks": "shifted",
    "global_stages": (),
    "abs_pos_embed": False,
    "patch_embed_act": "none",
    "mlp_conv": False,
    "conv_centre": "zero",
    "head_image": False,
    "head_ray": False,
}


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
    """Hyper-parameters of DarSwin-Unet. The defaults are the published model "exp1_64" (docs/reference.md#network);
    the options it does not have (head_kernel=1, unproject="cell", pos_conv) default to off."""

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
    # A depthwise 3x3 convolution on the token grid at the start of every stage, added to its input (a CPVT-style
    # position encoding generator: local radial and azimuth mixing, and position from the zero-padded centre and
    # rim; the azimuth wraps around). Off in the published model.
    pos_conv: bool = False
    # Token count merged into one by patch merging (and produced by expanding), along the azimuth.
    merge_factor: int = 4
    image_size: int = 64
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    spacing: str = "g"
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
        if self.spacing not in sampling.SPACINGS:
            raise ValueError(f"ModelConfig.spacing must be one of {sampling.SPACINGS}, got {self.spacing!r}")
        if self.unproject not in UNPROJECTIONS:
            raise ValueError(f"ModelConfig.unproject must be one of {UNPROJECTIONS}, got {self.unproject!r}")
        if not isinstance(self.pos_conv, bool):
            raise ValueError(f"ModelConfig.pos_conv must be true or false, got {self.pos_conv!r}")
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
    # the published rule reads the configured (unadjusted) window
    shift = (wr, wa // 4) if width >= 4 else (wa // 4, wr)
    rows_azimuth = window[1] if (height, width) == window else 2 * window[1] - 1
    rows_radial = 2 * window[0] - 1
    return StageGeometry(
        grid=(height, width),
        dim=config.embed_dim * 2**stage,
        heads=config.num_heads[stage],
        window=window,
        shift=shift,
        rows_azimuth=rows_azimuth,
        rows_radial=rows_radial,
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
    for key in ("depths", "num_heads", "window_size", "patch_kernel", "patch_kernel2"):
        if overrides.get(key) is not None and isinstance(overrides[key], (list, tuple)):
            overrides[key] = tuple(int(v) for v in overrides[key])
    if isinstance(overrides.get("remat"), list):  # from JSON
        overrides["remat"] = tuple(overrides["remat"])
    return dataclasses.replace(CONFIGS[name], **overrides).validate()
