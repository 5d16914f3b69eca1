"""The lens estimator: a small CNN that reads a fisheye image and predicts its lens as the equivalent unified ξ
(`lens_fit.equivalent_xi`: the unified lens whose curve, normalised at the FOV rim, is closest to the camera's).

The image is the fisheye as every model here reads it: the `fov_deg` circle inscribed in the square input, black and
masked outside. Each level is two 3x3 conv + BatchNorm + ReLU blocks and 2x2 max pooling; the input carries its
pixel radius as a fourth channel, and the last map is flattened rather than pooled, because where in the image a
line bends is what tells one lens from another. A dense layer and a softplus give ξ >= 0. Docs:
docs/lenses.md#without-a-calibration-the-lens-estimator.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax import lens

__all__ = ["ESTIMATOR_CONFIGS", "LensEstimator", "LensEstimatorConfig", "estimator_config"]


@dataclasses.dataclass(frozen=True)
class LensEstimatorConfig:
    """The estimator's sizes: conv widths per level (2x2 pooling between levels), the input size, the dense layer."""

    widths: tuple[int, ...] = (16, 32, 64, 128)
    hidden: int = 64
    image_size: int = 64
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    bn_momentum: float = 0.9
    bn_eps: float = 1e-5

    def validate(self) -> LensEstimatorConfig:
        if not self.widths or any(w < 1 for w in self.widths) or self.hidden < 1:
            raise ValueError(
                f"LensEstimatorConfig: widths and hidden must be positive, got {self.widths}, {self.hidden}"
            )
        if self.image_size % 2 ** (len(self.widths) - 1):
            raise ValueError(
                f"LensEstimatorConfig: image_size {self.image_size} must be divisible by 2**(levels-1) = "
                f"{2 ** (len(self.widths) - 1)}"
            )
        lens.check_lens(0.0, self.fov_deg)
        return self


ESTIMATOR_CONFIGS: dict[str, LensEstimatorConfig] = {
    "default": LensEstimatorConfig(),
    "tiny": LensEstimatorConfig(widths=(8, 16, 16), hidden=16, image_size=32),  # tests: a model in seconds
}


def estimator_config(name: str = "default", **overrides: Any) -> LensEstimatorConfig:
    """The named estimator configuration with fields overridden; validated."""
    from darswin_jax.models.baseline_config import named_config

    return named_config(ESTIMATOR_CONFIGS, name, overrides, "the lens estimator")


class _Conv(nnx.Module):
    def __init__(self, cin: int, cout: int, config: LensEstimatorConfig, *, rngs: nnx.Rngs):
        self.conv = nnx.Conv(cin, cout, (3, 3), padding="SAME", use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(cout, momentum=config.bn_momentum, epsilon=config.bn_eps, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return jax.nn.relu(self.bn(self.conv(x)))


class LensEstimator(nnx.Module):
    """(image (B, S, S, Cin) normalised[, lens]) → the equivalent unified ξ (B,) >= 0. A lens argument is accepted
    (every model here is called as model(image, lens)) and ignored: the estimator is what finds it."""

    def __init__(self, config: LensEstimatorConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config = config
        w = config.widths
        cins = [config.in_chans + 1, *w[:-1]]
        self.levels = nnx.List(
            [
                nnx.List([_Conv(c, o, config, rngs=rngs), _Conv(o, o, config, rngs=rngs)])
                for c, o in zip(cins, w, strict=True)
            ]
        )
        side = config.image_size // 2 ** (len(w) - 1)
        self.hidden = nnx.Linear(side * side * w[-1], config.hidden, rngs=rngs)
        self.out = nnx.Linear(config.hidden, 1, rngs=rngs)

    def __call__(self, image: jax.Array, lens_: Any = None) -> jax.Array:
        image = jnp.asarray(image)
        s, cin = self.config.image_size, self.config.in_chans
        if image.ndim != 4 or image.shape[1:] != (s, s, cin):
            raise ValueError(f"LensEstimator: image must be (B, {s}, {s}, {cin}), got {tuple(image.shape)}")
        t = np.linspace(-1.0, 1.0, s, dtype=np.float32)  # the fisheye convention: corner pixel centres at ±1
        radius = np.hypot(t[:, None], t[None, :])[None, :, :, None]
        radius = jnp.broadcast_to(jnp.asarray(radius, image.dtype), (*image.shape[:3], 1))
        x = jnp.concatenate([image, radius], axis=-1)
        for i, (first, second) in enumerate(self.levels):
            if i:
                x = nnx.max_pool(x, (2, 2), strides=(2, 2))
            x = second(first(x))
        x = jax.nn.relu(self.hidden(x.reshape(x.shape[0], -1)))
        return jax.nn.softplus(self.out(x)[:, 0])
