"""Configurations of the Cartesian baselines (docs/model.md#baselines): a "tiny" CPU size and a "paper" size each.

Two families: `SwinBaselineConfig` for the transformer baselines (swin-unet, swin-undis-unet, swin-upernet,
swin-undis-upernet, dat-upernet: the model name picks the decoder, the undistortion and the attention; the config
holds the sizes) and `CnnUnetConfig` for cnn-unet. Every field can be overridden, as for DarSwin-Unet's
`get_config`: ``baseline_config("swin", "tiny", embed_dim=32)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from darswin_jax import lens
from darswin_jax.models.config import drop_path_schedule

__all__ = ["BASELINE_CONFIGS", "CnnUnetConfig", "SwinBaselineConfig", "baseline_config", "named_config"]


@dataclasses.dataclass(frozen=True)
class SwinBaselineConfig:
    """A Cartesian Swin (or DAT) encoder with a Swin-Unet or UPerNet decoder and DarSwin-Unet's depth head.

    Defaults: the "paper" size. The paper fixes the token layout of every baseline (2x2 patches, 4x4 windows, 1024
    tokens on 64 x 64, "Training details"); the widths and depths are Swin-T's (embed 96, depths 2, 2, 6, 2, heads
    3, 6, 12, 24), with UPerNet's 512 channels as the Swin-T UPerNet uses them.
    """

    embed_dim: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    patch_size: int = 2
    window_size: int = 4
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    # Stochastic depth, linearly from 0 over the encoder blocks; the Swin-Unet decoder reuses the encoder's rates.
    drop_path_rate: float = 0.2
    layernorm_eps: float = 1e-5
    # UPerNet: channels of its pyramid pooling and FPN, and the pooling scales of its pyramid pooling module.
    uper_channels: int = 512
    pool_scales: tuple[int, ...] = (1, 2, 3, 6)
    # DAT (dat-upernet only): the stages whose odd blocks are deformable attention (DAT-T: the last two; the others
    # alternate plain and shifted windows as Swin does), and the offsets' range in tokens (tanh-bounded).
    deformable_stages: tuple[int, ...] = (2, 3)
    offset_range: float = 2.0
    # The depth head: DarSwin-Unet's residual head (`darswin_unet.ResidualHead`) on embed_dim channels at full size.
    head_kernel: int = 3
    head_bn_eps: float = 1e-5
    head_bn_init_scale: float = 1.0
    head_bn_momentum: float = 0.1
    image_size: int = 64
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    # Output depth = max_depth * sigmoid(logits).
    max_depth: float = 8.0
    num_classes: int = 8  # the classification variant's (encoder pre-training, `SwinClassifier`)

    @property
    def num_stages(self) -> int:
        return len(self.depths)

    def stage_dims(self) -> tuple[int, ...]:
        return tuple(self.embed_dim * 2**i for i in range(self.num_stages))

    def stage_grids(self) -> tuple[int, ...]:
        """Token grid side of each stage (32, 16, 8, 4 for 2x2 patches on 64 x 64)."""
        first = self.image_size // self.patch_size
        return tuple(first // 2**i for i in range(self.num_stages))

    def stage_window(self, stage: int) -> tuple[int, int]:
        """(window, shift) of a stage: Swin's rule, a grid no larger than the window is one unshifted window."""
        grid = self.stage_grids()[stage]
        if grid <= self.window_size:
            return grid, 0
        return self.window_size, self.window_size // 2

    def drop_path_rates(self) -> tuple[tuple[float, ...], ...]:
        return drop_path_schedule(self.drop_path_rate, self.depths)

    def validate(self) -> SwinBaselineConfig:
        n = self.num_stages
        if n < 1 or any(d < 1 for d in self.depths):
            raise ValueError(f"SwinBaselineConfig.depths must name at least one stage of >= 1 block, got {self.depths}")
        if len(self.num_heads) != n:
            raise ValueError(f"SwinBaselineConfig: depths has {n} stages but num_heads has {len(self.num_heads)}")
        for i, (c, h) in enumerate(zip(self.stage_dims(), self.num_heads, strict=True)):
            if h < 1 or c % h:
                raise ValueError(
                    f"SwinBaselineConfig: stage {i} has {c} channels, not divisible by num_heads[{i}] = {h}"
                )
        if self.embed_dim < 2 or self.embed_dim % 2:
            raise ValueError(f"SwinBaselineConfig.embed_dim must be even and >= 2, got {self.embed_dim}")
        if self.patch_size < 1 or self.image_size % (self.patch_size * 2 ** (n - 1)):
            raise ValueError(
                f"SwinBaselineConfig: image_size {self.image_size} must be divisible by patch_size * 2**(stages-1) = "
                f"{self.patch_size * 2 ** (n - 1)}"
            )
        if self.window_size < 1:
            raise ValueError(f"SwinBaselineConfig.window_size must be >= 1, got {self.window_size}")
        for i, grid in enumerate(self.stage_grids()):
            if grid % self.stage_window(i)[0]:
                raise ValueError(
                    f"SwinBaselineConfig: window {self.window_size} does not tile stage {i}'s {grid}x{grid} tokens"
                )
        if not 0.0 <= self.drop_path_rate < 1.0:
            raise ValueError(f"SwinBaselineConfig.drop_path_rate must be in [0, 1), got {self.drop_path_rate}")
        if self.uper_channels < 1 or not self.pool_scales or any(s < 1 for s in self.pool_scales):
            raise ValueError("SwinBaselineConfig: uper_channels and every pool scale must be >= 1")
        if any(s < 0 for s in self.deformable_stages):  # (stages past the last are the encoder's to refuse)
            raise ValueError(f"SwinBaselineConfig.deformable_stages must be >= 0, got {self.deformable_stages}")
        if self.head_kernel not in (1, 3):
            raise ValueError(f"SwinBaselineConfig.head_kernel must be 1 or 3, got {self.head_kernel!r}")
        if self.num_classes < 1:
            raise ValueError(f"SwinBaselineConfig.num_classes must be >= 1, got {self.num_classes}")
        return self


@dataclasses.dataclass(frozen=True)
class CnnUnetConfig:
    """A plain convolutional U-Net (Ronneberger et al. 2015): per level two 3x3 conv + BatchNorm + ReLU, 2x2 max
    pooling down, 2x2 transposed convs up, skip concatenation, a 1x1 conv to the depth logits.

    Defaults: the "paper" size, the original U-Net's widths (64 ... 1024, 31 M parameters).
    """

    widths: tuple[int, ...] = (64, 128, 256, 512, 1024)
    bn_momentum: float = 0.9  # Flax convention: running = momentum · running + (1 − momentum) · batch
    bn_eps: float = 1e-5
    image_size: int = 64
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    max_depth: float = 8.0
    num_classes: int = 8  # the classification variant's (encoder pre-training, `CnnClassifier`)

    def validate(self) -> CnnUnetConfig:
        if self.num_classes < 1:
            raise ValueError(f"CnnUnetConfig.num_classes must be >= 1, got {self.num_classes}")
        if not self.widths or any(w < 1 for w in self.widths):
            raise ValueError(f"CnnUnetConfig.widths must be positive channel counts, got {self.widths}")
        if self.image_size % 2 ** (len(self.widths) - 1):
            raise ValueError(
                f"CnnUnetConfig: image_size {self.image_size} must be divisible by 2**(levels-1) = "
                f"{2 ** (len(self.widths) - 1)}"
            )
        return self


BASELINE_CONFIGS: dict[str, dict[str, Any]] = {
    "swin": {
        "paper": SwinBaselineConfig(),
        # DarSwin-Unet tiny's sizes (embed 16, 2 blocks per stage, heads 1, 1, 2, 4): 0.6-1 M parameters.
        "tiny": SwinBaselineConfig(
            embed_dim=16, depths=(2, 2, 2, 2), num_heads=(1, 1, 2, 4), drop_path_rate=0.1, uper_channels=32
        ),
    },
    "cnn": {
        "paper": CnnUnetConfig(),
        # Four levels of 24 ... 192 channels: 1.1 M parameters, DarSwin-Unet tiny's order of size.
        "tiny": CnnUnetConfig(widths=(24, 48, 96, 192)),
    },
}


def baseline_config(family: str, name: str = "tiny", **overrides) -> Any:
    """The named configuration ("tiny", "paper") of a baseline family ("swin", "cnn") with fields overridden;
    validated. JSON lists (from run.json or --set) become tuples."""
    return named_config(BASELINE_CONFIGS[family], name, overrides, f"a {family} baseline")


def named_config(configs: dict[str, Any], name: str, overrides: dict[str, Any], what: str) -> Any:
    """configs[name] with fields overridden, validated (its `validate()`); a ValueError names an unknown config or
    field. JSON lists (from run.json or --set) become tuples where the field is a tuple."""
    if name not in configs:
        raise ValueError(f"unknown config {name!r} for {what}; choose one of {sorted(configs)}")
    base = configs[name]
    fields = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown {type(base).__name__} field(s) {unknown}; known fields: {sorted(fields)}")
    overrides = dict(overrides)
    for key, value in overrides.items():
        if isinstance(getattr(base, key), tuple):
            value = value if isinstance(value, (list, tuple)) else (value,)
            overrides[key] = tuple(value)
    return dataclasses.replace(base, **overrides).validate()
