"""The classification variant: the DarSwin encoder, LayerNorm, mean pool over tokens, linear head.

The DarSwin-Unet encoders were pre-trained this way on distorted tiny-ImageNet (docs/reference.md#training); the
encoder's parameter tree is the same as `DarSwinUnet.encoder`, so pre-trained weights transfer with
`nnx.update(unet.encoder, nnx.state(classifier.encoder))`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from darswin_jax import autodiff
from darswin_jax.lens import RadialLens, lens_shape
from darswin_jax.models.config import ModelConfig, stage_geometry
from darswin_jax.models.darswin_unet import DarSwinEncoder
from darswin_jax.models.layers import Dense, LayerNorm

__all__ = ["DarSwinClassifier"]


class DarSwinClassifier(nnx.Module):
    """(image (B, S, S, Cin) normalised, xi (B,) or a `lens.RadialLens` batch of that shape) → class logits
    (B, num_classes)."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config = config
        self.encoder = DarSwinEncoder(config, rngs=rngs)
        dim = stage_geometry(config, config.num_stages - 1).dim
        self.norm = LayerNorm(dim, eps=config.layernorm_eps)
        self.head = Dense(dim, config.num_classes, use_bias=True, rngs=rngs)

    def __call__(self, image: jax.Array, lens) -> jax.Array:
        image = jnp.asarray(image)
        lens = lens if isinstance(lens, RadialLens) else jnp.asarray(lens)
        size, cin = self.config.image_size, self.config.in_chans
        if image.ndim != 4 or image.shape[1:] != (size, size, cin):
            raise ValueError(f"DarSwinClassifier: image must be (B, {size}, {size}, {cin}), got {tuple(image.shape)}")
        if lens_shape(lens) != image.shape[:1]:
            raise ValueError(
                f"DarSwinClassifier: the lens must have shape ({image.shape[0]},) (or be a lens batch of that shape), "
                f"got {lens_shape(lens)}"
            )
        with autodiff.for_config(self.config.speed_option("hand_vjp")):
            x, _ = self.encoder(image, lens)
            return self.head(jnp.mean(self.norm(x), axis=1))
