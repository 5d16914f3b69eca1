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

from darswin_jax.autodiff import hand_vjp

__all__ = [
    "BatchNorm",
    "Dense",
    "LayerNorm",
    "batch_norm_train",
    "colsum",
    "conv_uniform",
    "drop_path",
    "gelu",
    "kaiming_normal",
    "layer_norm",
    "linear",
    "ln_input_grad",
    "ln_stats",
    "ln_linear",
    "ln_mlp",
    "relu",
    "softmax",
    "trunc_normal",
    "zeros_after",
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
    autodiff of the same expression, which it fuses badly next to the matmul gradients
    (docs/performance.md#layernorm-backward).
    """
    return _layer_norm_fwd(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    normed, _, rstd = ln_stats(x, eps)
    return normed * scale + bias, (normed, rstd, scale)


def _layer_norm_bwd(eps, res, dy):
    normed, rstd, scale = res
    return ln_input_grad(dy, normed, rstd, scale)


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)
layer_norm = hand_vjp(layer_norm)


@jax.custom_vjp
def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as torch.nn.GELU(); its VJP recomputes Φ(x) + x·φ(x) from x."""
    return jax.nn.gelu(x, approximate=False)


def _gelu_fwd(x):
    return gelu(x), x


def _gelu_bwd(x, dy):
    cdf, pdf = _normal_cdf_pdf(x)
    return (dy * (cdf + x * pdf),)


def _normal_cdf_pdf(x):
    """Φ(x) and φ(x) of the standard normal: GELU(x) = x·Φ(x), GELU'(x) = Φ(x) + x·φ(x)."""
    cdf = 0.5 * (1.0 + jax.lax.erf(x * (1.0 / math.sqrt(2.0))))
    pdf = jnp.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))
    return cdf, pdf


gelu.defvjp(_gelu_fwd, _gelu_bwd)
gelu = hand_vjp(gelu)


# Fused transformer pieces with hand-written VJPs. They compute exactly what the plain expressions compute; the
# backward passes are written so that XLA:CPU runs them fast and a scan over blocks saves little:
# - parameter gradients summed over tokens are matmuls (a ones-row, or xᵀ·dy), never reductions that XLA:CPU
#   fuses into the scan's gradient stacking as slow strided loops;
# - LayerNorm outputs and the GELU output are recomputed from the block's input and the pre-activation instead
#   of being saved (the residuals per token drop from ~15.5·C to ~10.5·C floats in a Swin block).


def _rows(a: jax.Array) -> jax.Array:
    return a.reshape(-1, a.shape[-1])


def colsum(a: jax.Array) -> jax.Array:
    """Sum over every axis but the last, as a matmul with a ones row."""
    a = _rows(a)
    return (jnp.ones((1, a.shape[0]), a.dtype) @ a)[0]


def _wgrad(x: jax.Array, dy: jax.Array) -> jax.Array:
    """Kernel gradient xᵀ·dy over every axis but the last: (..., din), (..., dout) → (din, dout)."""
    return jax.lax.dot_general(_rows(x), _rows(dy), (((0,), (0,)), ((), ())))


def zeros_after(value: jax.Array, shape: tuple[int, ...], dtype) -> jax.Array:
    """Zeros of `shape` that XLA cannot create before `value` exists (for loop-carried accumulators).

    Constant zeros have no operands, so XLA:CPU's scheduler may materialise them long before the loop that fills
    them runs (and share equal ones between loops through copies). `value · 0` is not folded by XLA (it is NaN for
    a non-finite value), which ties the buffer to `value`'s producer.
    """
    if jnp.issubdtype(dtype, jnp.floating):
        return jnp.full(shape, value.reshape(-1)[0].astype(dtype) * 0, dtype)
    return jnp.zeros(shape, dtype)


def ln_stats(x, eps):
    mean = jnp.mean(x, axis=-1, keepdims=True)
    centred = x - mean
    rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
    return centred * rstd, mean, rstd


def ln_input_grad(dxhat, normed, rstd, scale):
    """LayerNorm backward: gradients of x, scale and bias from the gradient of its output."""
    g = dxhat * scale
    dx = rstd * (g - jnp.mean(g, axis=-1, keepdims=True) - normed * jnp.mean(g * normed, axis=-1, keepdims=True))
    return dx, colsum(dxhat * normed), colsum(dxhat)


@jax.custom_vjp
def linear(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """x @ kernel + bias over the last axis; kernel (din, dout), bias (dout,)."""
    return x @ kernel + bias


def _linear_fwd(x, kernel, bias):
    return linear(x, kernel, bias), (x, kernel)


def _linear_bwd(res, dy):
    x, kernel = res
    return dy @ kernel.T, _wgrad(x, dy), colsum(dy)


linear.defvjp(_linear_fwd, _linear_bwd)
linear = hand_vjp(linear)


@partial(jax.custom_vjp, nondiff_argnums=(5,))
def ln_linear(x, scale, bias, kernel, kernel_bias, eps: float):
    """layer_norm(x, scale, bias, eps) @ kernel + kernel_bias; saves x and two per-token statistics only."""
    return _ln_linear_fwd(x, scale, bias, kernel, kernel_bias, eps)[0]


def _ln_linear_fwd(x, scale, bias, kernel, kernel_bias, eps):
    normed, mean, rstd = ln_stats(x, eps)
    y = (normed * scale + bias) @ kernel + kernel_bias
    return y, (x, mean, rstd, scale, bias, kernel)


def _ln_linear_bwd(eps, res, dy):
    x, mean, rstd, scale, bias, kernel = res
    normed = (x - mean) * rstd
    dxhat = dy @ kernel.T
    dx, dscale, dbias = ln_input_grad(dxhat, normed, rstd, scale)
    return dx, dscale, dbias, _wgrad(normed * scale + bias, dy), colsum(dy)


ln_linear.defvjp(_ln_linear_fwd, _ln_linear_bwd)
ln_linear = hand_vjp(ln_linear)


@partial(jax.custom_vjp, nondiff_argnums=(7,))
def ln_mlp(x, scale, bias, kernel1, bias1, kernel2, bias2, eps: float):
    """The Swin MLP branch: gelu(layer_norm(x) @ kernel1 + bias1) @ kernel2 + bias2 (exact GELU).

    Saves x, two per-token statistics and the pre-activation; the normalised input and the GELU output are
    recomputed in the backward pass.
    """
    return _ln_mlp_fwd(x, scale, bias, kernel1, bias1, kernel2, bias2, eps)[0]


def _ln_mlp_fwd(x, scale, bias, kernel1, bias1, kernel2, bias2, eps):
    normed, mean, rstd = ln_stats(x, eps)
    h = (normed * scale + bias) @ kernel1 + bias1
    y = jax.nn.gelu(h, approximate=False) @ kernel2 + bias2
    return y, (x, mean, rstd, h, scale, bias, kernel1, kernel2)


def _ln_mlp_bwd(eps, res, dy):
    x, mean, rstd, h, scale, bias, kernel1, kernel2 = res
    cdf, pdf = _normal_cdf_pdf(h)
    dkernel2 = _wgrad(h * cdf, dy)
    dh = (dy @ kernel2.T) * (cdf + h * pdf)
    normed = (x - mean) * rstd
    dkernel1 = _wgrad(normed * scale + bias, dh)
    dx, dscale, dbias = ln_input_grad(dh @ kernel1.T, normed, rstd, scale)
    return dx, dscale, dbias, dkernel1, colsum(dh), dkernel2, colsum(dy)


ln_mlp.defvjp(_ln_mlp_fwd, _ln_mlp_bwd)
ln_mlp = hand_vjp(ln_mlp)


def drop_path(x: jax.Array, rate: jax.Array | float, key: jax.Array) -> jax.Array:
    """Stochastic depth per sample (timm DropPath): zero a sample's branch with probability `rate`, else / (1 − rate).

    x (B, ...) is the residual branch; `rate` may be traced (scan over blocks with different rates). Written as a
    per-sample scale, so its gradient needs only that (B, 1, ...) scale (a `where` would save full-size masks).
    """
    keep = 1.0 - rate
    mask = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return x * (mask.astype(x.dtype) / keep)


@jax.custom_vjp
def softmax(x: jax.Array) -> jax.Array:
    """Softmax over the last axis (as jax.nn.softmax); its VJP saves the output only (autodiff saves two)."""
    return jax.nn.softmax(x, axis=-1)


def _softmax_fwd(x):
    y = jax.nn.softmax(x, axis=-1)
    return y, y


def _softmax_bwd(y, dy):
    return (y * (dy - jnp.sum(dy * y, axis=-1, keepdims=True)),)


softmax.defvjp(_softmax_fwd, _softmax_bwd)
softmax = hand_vjp(softmax)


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


@partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def batch_norm_train(x, scale, bias, eps: float, relu: bool):
    """Training-mode BatchNorm over all but the last axis (biased batch variance), optionally followed by ReLU.

    → (y, batch mean, batch variance); the statistics are for the running averages and carry no gradient.
    The VJP saves x and the two statistics, and recomputes the normalised input and the ReLU mask.
    """
    return _batch_norm_train_fwd(x, scale, bias, eps, relu)[0]


def _batch_norm_train_fwd(x, scale, bias, eps, relu):
    rows = _rows(x)
    inv = 1.0 / rows.shape[0]
    mean = colsum(rows) * inv
    var = colsum(jnp.square(rows - mean)) * inv
    rstd = jax.lax.rsqrt(var + eps)
    y = (x - mean) * rstd * scale + bias
    if relu:
        y = jnp.maximum(y, 0.0)
    return (y, mean, var), (x, mean, rstd, scale, bias)


def _batch_norm_train_bwd(eps, relu, res, cts):
    x, mean, rstd, scale, bias = res
    dy = cts[0]  # the statistics' cotangents are ignored: they only feed the running averages
    normed = (x - mean) * rstd
    if relu:
        dy = jnp.where(normed * scale + bias > 0, dy, 0.0)
    rows_dy, rows_n = _rows(dy), _rows(normed)
    inv = 1.0 / rows_dy.shape[0]
    dscale, dbias = colsum(rows_dy * rows_n), colsum(rows_dy)
    dx = rstd * scale * (dy - dbias * inv - normed * (dscale * inv))
    return dx, dscale, dbias


batch_norm_train.defvjp(_batch_norm_train_fwd, _batch_norm_train_bwd)
batch_norm_train = hand_vjp(batch_norm_train)


@jax.custom_vjp
def relu(x: jax.Array) -> jax.Array:
    """max(x, 0); its VJP saves the output only (the mask is output > 0)."""
    return jnp.maximum(x, 0.0)


def _relu_fwd(x):
    y = jnp.maximum(x, 0.0)
    return y, y


def _relu_bwd(y, dy):
    return (jnp.where(y > 0, dy, 0.0),)


relu.defvjp(_relu_fwd, _relu_bwd)
relu = hand_vjp(relu)
