"""Small building blocks shared by the DarSwin models: norms, initialisers, the PyTorch-semantics BatchNorm.

Parameters are stored in JAX layouts: dense kernels (in, out), conv kernels (kh, kw, in, out) (HWIO),
activations channels-last. `darswin_jax.models.convert` maps the PyTorch layouts onto these.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = [
    "BatchNorm",
    "conv_uniform",
    "drop_path",
    "gelu",
    "kaiming_normal",
    "layer_norm",
    "trunc_normal",
]


def trunc_normal(key: jax.Array, shape: tuple[int, ...], std: float = 0.02) -> jax.Array:
    """timm's trunc_normal_(std) as the published init uses it: truncated at ±2 absolute, i.e. ~ N(0, std²)."""
    return jnp.clip(jax.random.normal(key, shape, jnp.float32) * std, -2.0, 2.0)


def conv_uniform(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    """PyTorch's default Conv/ConvTranspose init (kaiming_uniform(a=√5)): U(−1/√fan_in, 1/√fan_in)."""
    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def kaiming_normal(key: jax.Array, shape: tuple[int, ...], fan_in: int) -> jax.Array:
    """PyTorch kaiming_normal_(nonlinearity="relu", mode="fan_in"): N(0, 2 / fan_in)."""
    return jax.random.normal(key, shape, jnp.float32) * math.sqrt(2.0 / fan_in)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    """LayerNorm over the last axis (biased variance, PyTorch semantics); scale, bias (C,).

    Its hand-written VJP (the textbook LayerNorm gradient from the saved normalised input) replaces XLA:CPU's
    autodiff of the same expression, which it fuses badly next to the matmul gradients (shared/jax_notes.md §9).
    """
    return _layer_norm_fwd(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
    normed = centred * rstd
    return normed * scale + bias, (normed, rstd, scale)


def _layer_norm_bwd(eps, res, dy):
    normed, rstd, scale = res
    g = dy * scale
    dx = rstd * (g - jnp.mean(g, axis=-1, keepdims=True) - normed * jnp.mean(g * normed, axis=-1, keepdims=True))
    axes = tuple(range(dy.ndim - 1))
    return dx, jnp.sum(dy * normed, axis=axes), jnp.sum(dy, axis=axes)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


@jax.custom_vjp
def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as torch.nn.GELU(); its VJP recomputes Φ(x) + x·φ(x) from x."""
    return jax.nn.gelu(x, approximate=False)


def _gelu_fwd(x):
    return gelu(x), x


def _gelu_bwd(x, dy):
    cdf = 0.5 * (1.0 + jax.lax.erf(x * (1.0 / math.sqrt(2.0))))
    pdf = jnp.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))
    return (dy * (cdf + x * pdf),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)


def drop_path(x: jax.Array, rate: jax.Array | float, key: jax.Array) -> jax.Array:
    """Stochastic depth per sample (timm DropPath): zero a sample's branch with probability `rate`, else / (1 − rate).

    x (B, ...) is the residual branch; `rate` may be traced (scan over blocks with different rates).
    """
    keep = 1.0 - rate
    mask = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return jnp.where(mask, x / keep, jnp.zeros_like(x))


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

    def __call__(self, x: jax.Array) -> jax.Array:
        if self.use_running_average:
            mean, var = self.mean[...], self.var[...]
        else:
            axes = tuple(range(x.ndim - 1))
            mean = jnp.mean(x, axis=axes)
            var = jnp.mean(jnp.square(x - mean), axis=axes)
            count = math.prod(x.shape[:-1])
            unbiased = var * (count / max(count - 1, 1))
            m = self.momentum
            self.mean[...] = (1 - m) * self.mean[...] + m * jax.lax.stop_gradient(mean)
            self.var[...] = (1 - m) * self.var[...] + m * jax.lax.stop_gradient(unbiased)
        return (x - mean) * jax.lax.rsqrt(var + self.eps) * self.scale[...] + self.bias[...]
