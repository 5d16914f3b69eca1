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
    # (rings, azimuths): read the image on a polar grid first (rings uniform in radius out to the FOV circle),
    # convolve it with the azimuth wrapping round, and pool over azimuth (exact invariance to turning the camera)
    polar: tuple[int, int] | None = None
    stem_stride: int = 1  # 2: the first conv is 4x4 with stride 2 (a 128-px input at the cost of a 64-px one)

    def validate(self) -> LensEstimatorConfig:
        if not self.widths or any(w < 1 for w in self.widths) or self.hidden < 1:
            raise ValueError(
                f"LensEstimatorConfig: widths and hidden must be positive, got {self.widths}, {self.hidden}"
            )
        if self.stem_stride not in (1, 2) or (self.stem_stride == 2 and self.polar is not None):
            raise ValueError(f"LensEstimatorConfig.stem_stride must be 1 or 2 (1 with polar), got {self.stem_stride}")
        if self.image_size % (self.stem_stride * 2 ** (len(self.widths) - 1)):
            raise ValueError(
                f"LensEstimatorConfig: image_size {self.image_size} must be divisible by stem_stride·2**(levels-1) = "
                f"{self.stem_stride * 2 ** (len(self.widths) - 1)}"
            )
        if self.polar is not None:
            levels = 2 ** (len(self.widths) - 1)
            if len(self.polar) != 2 or any(n % levels or n < levels for n in self.polar):
                raise ValueError(
                    f"LensEstimatorConfig.polar must be (rings, azimuths), multiples of {levels}, got {self.polar}"
                )
        lens.check_lens(0.0, self.fov_deg)
        return self


ESTIMATOR_CONFIGS: dict[str, LensEstimatorConfig] = {
    "default": LensEstimatorConfig(),
    "tiny": LensEstimatorConfig(widths=(8, 16, 16), hidden=16, image_size=32),  # tests: a model in seconds
}


def estimator_config(name: str = "default", **overrides: Any) -> LensEstimatorConfig:
    """The named estimator configuration with fields overridden; validated."""
    if name not in ESTIMATOR_CONFIGS:
        raise ValueError(f"unknown config {name!r} for the lens estimator; choose one of {sorted(ESTIMATOR_CONFIGS)}")
    base = ESTIMATOR_CONFIGS[name]
    fields = {f.name for f in dataclasses.fields(base)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown LensEstimatorConfig field(s) {unknown}; known fields: {sorted(fields)}")
    for key in ("widths", "polar"):
        if overrides.get(key) is not None:
            overrides = {**overrides, key: tuple(int(v) for v in overrides[key])}
    return dataclasses.replace(base, **overrides).validate()


class _Conv(nnx.Module):
    def __init__(self, cin: int, cout: int, config: LensEstimatorConfig, *, rngs: nnx.Rngs, stride: int = 1):
        self.polar = config.polar is not None
        padding = "VALID" if self.polar else "SAME"
        kernel = (3, 3) if stride == 1 else (2 * stride, 2 * stride)
        self.conv = nnx.Conv(cin, cout, kernel, strides=stride, padding=padding, use_bias=False, rngs=rngs)
        self.bn = nnx.BatchNorm(cout, momentum=config.bn_momentum, epsilon=config.bn_eps, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.polar:  # (B, rings, azimuths, C): zeros beyond the centre and the rim, the azimuth wraps round
            x = jnp.pad(x, ((0, 0), (1, 1), (0, 0), (0, 0)))
            x = jnp.concatenate([x[:, :, -1:], x, x[:, :, :1]], axis=2)
        return jax.nn.relu(self.bn(self.conv(x)))


def _polar_taps(size: int, rings: int, azimuths: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear taps of the polar grid in a size² image: flat pixel indices (rings·azimuths, 4) and weights."""
    rho = (np.arange(rings) + 0.5) / rings
    phi = 2 * np.pi * np.arange(azimuths) / azimuths
    u = rho[:, None] * np.cos(phi)[None, :]
    v = rho[:, None] * np.sin(phi)[None, :]
    x, y = (((c + 1) / 2 * (size - 1)).ravel() for c in (u, v))
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, size - 1), np.minimum(y0 + 1, size - 1)
    idx = np.stack([y0 * size + x0, y0 * size + x1, y1 * size + x0, y1 * size + x1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return idx.astype(np.int32), w.astype(np.float32)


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
                nnx.List([_Conv(c, o, config, rngs=rngs, stride=config.stem_stride if i == 0 else 1),
                          _Conv(o, o, config, rngs=rngs)])  # fmt: skip
                for i, (c, o) in enumerate(zip(cins, w, strict=True))
            ]
        )
        side = config.image_size // config.stem_stride // 2 ** (len(w) - 1)
        features = side * side * w[-1] if config.polar is None else config.polar[0] // 2 ** (len(w) - 1) * w[-1]
        self.hidden = nnx.Linear(features, config.hidden, rngs=rngs)
        self.out = nnx.Linear(config.hidden, 1, rngs=rngs)

    def __call__(self, image: jax.Array, lens_: Any = None) -> jax.Array:
        image = jnp.asarray(image)
        s, cin = self.config.image_size, self.config.in_chans
        if image.ndim != 4 or image.shape[1:] != (s, s, cin):
            raise ValueError(f"LensEstimator: image must be (B, {s}, {s}, {cin}), got {tuple(image.shape)}")
        if self.config.polar is None:
            t = np.linspace(-1.0, 1.0, s, dtype=np.float32)  # the fisheye convention: corner pixel centres at ±1
            radius = np.hypot(t[:, None], t[None, :])[None, :, :, None]
        else:
            rings, azimuths = self.config.polar
            idx, w = _polar_taps(s, rings, azimuths)
            flat = image.reshape(image.shape[0], s * s, cin)
            image = jnp.einsum("bpkc,pk->bpc", flat[:, idx], w).reshape(image.shape[0], rings, azimuths, cin)
            radius = np.broadcast_to(((np.arange(rings) + 0.5) / rings)[:, None], (rings, azimuths))[None, :, :, None]
        radius = jnp.broadcast_to(jnp.asarray(radius, image.dtype), (*image.shape[:3], 1))
        x = jnp.concatenate([image, radius], axis=-1)
        for i, (first, second) in enumerate(self.levels):
            if i:
                x = nnx.max_pool(x, (2, 2), strides=(2, 2))
            x = second(first(x))
        if self.config.polar is not None:
            x = jnp.mean(x, axis=2)  # over azimuth: a profile along the radius
        x = jax.nn.relu(self.hidden(x.reshape(x.shape[0], -1)))
        return jax.nn.softplus(self.out(x)[:, 0])
