"""Small building blocks shared by the DarSwin models: initialisers, Dense, LayerNorm, the PyTorch-semantics
BatchNorm, drop path. The ops with hand-written backward rules they call are in `models.ops`.

Parameters are stored in JAX layouts: dense kernels (in, out), conv kernels (kh, kw, in, out) (HWIO),
activations channels-last. `darswin_jax.models.convert` maps the PyTorch layouts onto these.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax.models.ops import batch_norm_train, layer_norm

__all__ = ["BatchNorm", "Dense", "LayerNorm", "conv_uniform", "drop_path", "kaiming_normal", "trunc_normal"]


def _drawn(draw, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """`draw(key, shape)` (float32), drawn eagerly at the next power of two of its size and cut on the host. With
    partitionable threefry each number depends only on its flat index, so these are the same numbers, and a model's
    many parameter shapes share a few compiled programs instead of compiling one each
    (docs/performance.md#initialising-a-model). Traced (jit, eval_shape), with the legacy threefry or another PRNG
    (rbg's numbers may depend on the shape drawn): `draw(key, shape)` itself."""
    n = math.prod(shape)
    if isinstance(key, jax.core.Tracer) or n == 0 or not _index_keyed(key):
        return draw(key, shape)
    size = 1 << (n - 1).bit_length()
    return np.asarray(draw(key, (size,)))[:n].reshape(shape)


def _index_keyed(key: jax.Array) -> bool:
    """Whether `key`'s numbers depend on their flat index only: partitionable threefry."""
    return getattr(jax.config, "jax_threefry_partitionable", True) and str(jax.random.key_impl(key)) == "threefry2x32"


def trunc_normal(key: jax.Array, shape: tuple[int, ...], std: float = 0.02) -> jax.Array:
    """timm's trunc_normal_(std) as the published init uses it: truncated at ±2 absolute, i.e. ~ N(0, std²)."""
    x = _drawn(_normal, key, shape)
    if isinstance(x, np.ndarray):  # float32 products and bounds on the host: IEEE, the same as XLA's
        return jnp.asarray(np.clip(x * np.float32(std), np.float32(-2.0), np.float32(2.0)))
    return jnp.clip(x * std, -2.0, 2.0)


def conv_uniform(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    """PyTorch's default Conv/ConvTranspose init (kaiming_uniform(a=√5)): U(−1/√fan_in, 1/√fan_in)."""
    bound = 1.0 / math.sqrt(fan_in)
    return jnp.asarray(_drawn(lambda k, s: jax.random.uniform(k, s, jnp.float32, -bound, bound), key, shape))


def kaiming_normal(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    """PyTorch kaiming_normal_(nonlinearity="relu", mode="fan_in"): N(0, 2 / fan_in)."""
    x = _drawn(_normal, key, shape)
    scale = math.sqrt(2.0 / fan_in)
    return jnp.asarray(x * np.float32(scale)) if isinstance(x, np.ndarray) else x * scale


def _normal(key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    return jax.random.normal(key, shape, jnp.float32)


def drop_path(x: jax.Array, rate: jax.Array | float, key: jax.Array) -> jax.Array:
    """Stochastic depth per sample (timm DropPath): zero a sample's branch with probability `rate`, else / (1 − rate).

    x (B, ...) is the residual branch; `rate` may be traced (scan over blocks with different rates). Written as a
    per-sample scale, so its gradient needs only that (B, 1, ...) scale (a `where` would save full-size masks).
    """
    keep = 1.0 - rate
    mask = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return x * (mask.astype(x.dtype) / keep)


class Dense(nnx.Module):
    """Linear layer, kernel (in, out), trunc-normal(0.02) init and zero bias (the published `_init_weights`)."""

    def __init__(self, din: int, dout: int, *, use_bias: bool, rngs: nnx.Rngs):
        self.kernel = nnx.Param(trunc_normal(rngs.params(), (din, dout)))
        self.bias = nnx.Param(jnp.zeros((dout,), jnp.float32)) if use_bias else None

    def __call__(self, x: jax.Array) -> jax.Array:
        y = x @ self.kernel[...]
        return y if self.bias is None else y + self.bias[...]


class LayerNorm(nnx.Module):
    """LayerNorm over the last axis with a learnt scale (ones) and bias (zeros); see `layer_norm`."""

    def __init__(self, dim: int, *, eps: float):
        self.eps = eps
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((dim,), jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        return layer_norm(x, self.scale[...], self.bias[...], self.eps)


class BatchNorm(nnx.Module):
    """BatchNorm over all but the last axis with PyTorch semantics (BatchNorm2d on channels-last input).

    Training: normalise with the biased batch variance; update running_var with the unbiased one, running
    stats with momentum `momentum` (running = (1 − m)·running + m·batch). Eval: use the running statistics.
    `.train()` / `.eval()` switch through the `use_running_average` attribute.
    """

    def __init__(self, features: int, *, eps: float, momentum: float = 0.1, init_scale: float = 1.0):
        self.eps = eps
        self.momentum = momentum
        self.use_running_average = False
        self.scale = nnx.Param(jnp.full((features,), init_scale, jnp.float32))
        self.bias = nnx.Param(jnp.zeros((features,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((features,), jnp.float32))

    def __call__(self, x: jax.Array, *, relu: bool = False) -> jax.Array:
        """Normalise x (..., C); with relu=True the ReLU that follows is fused in (one saved tensor, not five)."""
        if self.use_running_average:
            y = (x - self.mean[...]) * jax.lax.rsqrt(self.var[...] + self.eps) * self.scale[...] + self.bias[...]
            return jax.nn.relu(y) if relu else y
        y, mean, var = batch_norm_train(x, self.scale[...], self.bias[...], self.eps, relu)
        count = math.prod(x.shape[:-1])
        unbiased = jax.lax.stop_gradient(var) * (count / max(count - 1, 1))
        m = self.momentum
        self.mean[...] = (1 - m) * self.mean[...] + m * jax.lax.stop_gradient(mean)
        self.var[...] = (1 - m) * self.var[...] + m * unbiased
        return y
