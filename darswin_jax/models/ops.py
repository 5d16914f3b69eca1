"""The model's hand-written backward rules, in one place: every `jax.custom_vjp` op of DarSwin-Unet.

Each op computes exactly what its plain forward expression computes; only the backward differs, written for
XLA:CPU's speed and memory. Each is wrapped by `autodiff.hand_vjp`, so one switch turns all of them off:
`ModelConfig(hand_vjp=False)`, the `autodiff.plain_autodiff()` context or DARSWIN_PLAIN_AUTODIFF=1 trace the plain
forwards and let JAX differentiate them (the fallback where the rules are not the fast choice, e.g. on a GPU;
tests/test_autodiff.py checks that whole-model gradients agree). The k-NN mean (`knn.unproject`) has its rule in
`darswin_jax.knn`: moving it here would make the geometry core import the models.

What each rule saves, as measured on the 2-core CPU (paper config, batch 8, unless said; docs/model.md "Speed and
memory", docs/performance.md):
- `layer_norm`: the textbook gradient from the saved normalised input. XLA:CPU's autodiff of LayerNorm, fused next
  to the matmul gradients, is the slow part of a Swin stage: 18 blocks at C = 384 took 1.9-2.6 s forward + backward
  unrolled, about 1.1 s without LayerNorm (docs/performance.md#layernorm-backward).
- `linear`, `ln_linear`, `ln_mlp`: parameter gradients summed over tokens as matmuls (a ones row, or xᵀ·dy), and
  the LayerNorm and GELU outputs recomputed instead of saved (residuals per token ~15.5·C → ~10.5·C floats in a
  Swin block): train step ~4.0 → ~3.05 s, step memory → 1325 MB, together; the LayerNorm parameter sums as
  matmuls with q/k/v split: −55 ms.
- `softmax` (saves its output only), `batch_norm_train` (BatchNorm with the ReLU fused in; saves its input and two
  statistics), together with drop path as a per-sample scale (`layers.drop_path`): residuals 1057 → 785 MB.
- `relu` (saves its output only): not measured on its own.
- `scan_blocks` (a Swin stage's blocks; residual and gradient buffers from zeros that depend on the stage's data):
  step memory 1048 → 732 MB; autodiff of `lax.scan` had 0.3-0.45 GB of early-materialised buffers live at the peak.
- `expand_norm_mean` (the fused final expansion's second conv, LayerNorm and k-mean in chunks, recomputed in the
  backward): step memory 1268 → 1048 MB; the expansion's forward + backward 303 → 215 ms (B = 8), 43 → 29 ms (B = 1).
- `conv3x3_nobias` (the head's 3×3 convs; kernel gradient as 9 tap matmuls in a loop): XLA's own kernel gradient
  is ~3x slower.

The choice between rule and plain forward is made when a function is traced (`autodiff.hand_vjp`).
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

from darswin_jax.autodiff import hand_vjp, use_plain_autodiff

__all__ = [
    "batch_norm_train",
    "colsum",
    "conv3x3_nobias",
    "expand_norm_mean",
    "layer_norm",
    "linear",
    "ln_input_grad",
    "ln_linear",
    "ln_mlp",
    "ln_stats",
    "relu",
    "scan_blocks",
    "softmax",
    "zeros_after",
]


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


def _normal_cdf_pdf(x):
    """Φ(x) and φ(x) of the standard normal: GELU(x) = x·Φ(x), GELU'(x) = Φ(x) + x·φ(x)."""
    cdf = 0.5 * (1.0 + jax.lax.erf(x * (1.0 / math.sqrt(2.0))))
    pdf = jnp.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))
    return cdf, pdf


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


def scan_blocks(block, x: jax.Array, params, aux):
    """x ← block(x, params[i], aux[i]) for i = 0 … depth − 1 (pytrees stacked on a leading axis): `lax.scan`'s result.

    Differentiable in x and params (aux: per-block inputs without gradients, e.g. the shift parity, the drop-path
    rate and key). Its VJP keeps what autodiff of the scan keeps, each block's `jax.vjp` residuals, minus the ones
    that are the block's own parameters (re-sliced from `params` in the backward), but it allocates the stacked
    residual and gradient buffers itself, from zeros that depend on the stage's input (forward) and output
    cotangent (backward). Autodiff of `lax.scan` creates them from constant zeros, which XLA:CPU's scheduler
    materialises early and shares between equal-shaped stages through copies: in the paper model's training step
    ~0.3-0.45 GB of such buffers were live at the step's peak, before their loops ran.
    """
    if use_plain_autodiff():
        return jax.lax.scan(lambda c, xs: (block(c, *xs), None), x, (params, aux))[0]
    depth = jax.tree.leaves(params)[0].shape[0]
    layout = {}  # set while tracing the forward: the residual pytree's structure and where each leaf comes from

    def residuals(x, p, a):
        y, pullback = jax.vjp(lambda x, p: block(x, p, a), x, p)
        leaves, treedef = jax.tree.flatten(pullback)
        inputs = jax.tree.leaves(p)
        sources = []  # per leaf: index of the parameter it is, None (stacked per block) or a constant
        for leaf in leaves:
            index = next((j for j, q in enumerate(inputs) if leaf is q), None)
            if index is None and not isinstance(leaf, jax.core.Tracer):
                index = ("constant", leaf)
            sources.append(index)
        saved = [leaf for leaf, s in zip(leaves, sources, strict=True) if s is None]
        return y, saved, treedef, sources

    def at(tree, i):
        return jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i, keepdims=False), tree)

    def put(stacks, values, i):
        return jax.tree.map(lambda s, v: jax.lax.dynamic_update_index_in_dim(s, v, i, 0), stacks, values)

    @jax.custom_vjp
    def scanned(x, params, aux):
        return jax.lax.scan(lambda c, xs: (block(c, *xs), None), x, (params, aux))[0]

    def fwd(x, params, aux):
        shapes = jax.eval_shape(lambda x, p, a: residuals(x, p, a)[1], x, at(params, 0), at(aux, 0))
        buffers = [zeros_after(x, (depth, *s.shape), s.dtype) for s in shapes]

        def body(i, carry):
            x, buffers = carry
            y, saved, treedef, sources = residuals(x, at(params, i), at(aux, i))
            layout.update(treedef=treedef, sources=sources)
            return y, put(buffers, saved, i)

        y, buffers = jax.lax.fori_loop(0, depth, body, (x, buffers))
        return y, (buffers, params, aux)

    def bwd(res, ct):
        buffers, params, aux = res
        treedef, sources = layout["treedef"], layout["sources"]
        grads = jax.tree.map(lambda a: zeros_after(ct, a.shape, a.dtype), params)

        def body(j, carry):
            ct, grads = carry
            i = depth - 1 - j
            p = at(params, i)
            inputs, stored = jax.tree.leaves(p), iter(at(buffers, i))
            leaves = [next(stored) if s is None else s[1] if isinstance(s, tuple) else inputs[s] for s in sources]
            dx, dp = jax.tree.unflatten(treedef, leaves)(ct)
            return dx, put(grads, dp, i)

        ct, grads = jax.lax.fori_loop(0, depth, body, (ct, grads))
        return ct, grads, None

    scanned.defvjp(fwd, bwd)
    return scanned(x, params, aux)


def _chunk_rows(first, wm, m_bias, row_mid, tile_group):
    """The chunk's second-conv outputs before the LayerNorm: (tiles, tile, C), and the rows they came from."""
    x = first.at[row_mid].get(mode="promise_in_bounds")
    return x, jnp.einsum("ntc,ncd->ntd", x, wm[tile_group]) + m_bias


@partial(jax.custom_vjp, nondiff_argnums=(8, 9, 10))
def expand_norm_mean(first, wm, m_bias, scale, bias, row_mid, tile_group, row_pixel, num_pixels, k, eps):
    """Σ over the rows r of pixel p of LayerNorm(first[row_mid[r]] @ wm[group(r)] + m_bias) / k → (num_pixels, C).

    first (N, C) the first conv's outputs; wm (groups, C, C) the second conv's kernel per position; row_mid,
    row_pixel (chunks, tiles, tile) int32 and tile_group (chunks, tiles): each row's first-conv row and output
    pixel (num_pixels for padding) and each tile's kernel position. One chunk of tiles at a time, forward and
    backward: the backward recomputes a chunk's rows from `first` instead of saving them, so the residuals are
    only the inputs (the published model's 39 MB-per-image expansion tensor, and even the ~7 MB per image of
    gathered rows, never exist whole).
    """
    c = first.shape[-1]

    def chunk(i, out):
        _, y = _chunk_rows(first, wm, m_bias, row_mid[i], tile_group[i])
        return out.at[row_pixel[i]].add(layer_norm(y, scale, bias, eps) * (1.0 / k), mode="drop")

    return jax.lax.fori_loop(0, row_mid.shape[0], chunk, jnp.zeros((num_pixels, c), first.dtype))


def _expand_norm_mean_fwd(first, wm, m_bias, scale, bias, row_mid, tile_group, row_pixel, num_pixels, k, eps):
    out = expand_norm_mean(first, wm, m_bias, scale, bias, row_mid, tile_group, row_pixel, num_pixels, k, eps)
    return out, (first, wm, m_bias, scale, row_mid, tile_group, row_pixel)


def _expand_norm_mean_bwd(num_pixels, k, eps, res, g):
    first, wm, m_bias, scale, row_mid, tile_group, row_pixel = res
    c = wm.shape[-1]

    def chunk(i, acc):
        d_first, d_wm, d_mb, d_scale, d_bias = acc
        x, y = _chunk_rows(first, wm, m_bias, row_mid[i], tile_group[i])
        normed, _, rstd = ln_stats(y, eps)
        g_rows = g.at[row_pixel[i]].get(mode="fill", fill_value=0) * (1.0 / k)
        dy, ds, db = ln_input_grad(g_rows, normed, rstd, scale)
        d_wm = d_wm.at[tile_group[i]].add(jnp.einsum("ntc,ntd->ncd", x, dy))
        dx = jnp.einsum("ntd,ncd->ntc", dy, wm[tile_group[i]])
        d_first = d_first.at[row_mid[i]].add(dx, mode="promise_in_bounds")
        return d_first, d_wm, d_mb + colsum(dy), d_scale + ds, d_bias + db

    init = (
        zeros_after(g, first.shape, first.dtype), jnp.zeros_like(wm), jnp.zeros((c,), g.dtype),
        jnp.zeros((c,), g.dtype), jnp.zeros((c,), g.dtype),
    )  # fmt: skip
    d_first, d_wm, d_mb, d_scale, d_bias = jax.lax.fori_loop(0, row_mid.shape[0], chunk, init)
    return d_first, d_wm, d_mb, d_scale, d_bias, None, None, None


expand_norm_mean.defvjp(_expand_norm_mean_fwd, _expand_norm_mean_bwd)
expand_norm_mean = hand_vjp(expand_norm_mean)


def _conv3x3_plain(x: jax.Array, kernel: jax.Array) -> jax.Array:
    return jax.lax.conv_general_dilated(x, kernel, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))


@jax.custom_vjp
def conv3x3_nobias(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """3x3 conv, padding 1, NHWC/HWIO. Its VJP avoids XLA:CPU's slow kernel-gradient convolution."""
    return _conv3x3_plain(x, kernel)


def _conv3x3_fwd(x, kernel):
    return _conv3x3_plain(x, kernel), (x, kernel)


def _conv3x3_bwd(res, g):
    x, kernel = res
    # Input gradient: the same conv with the kernel flipped and in/out swapped (a fast forward conv).
    dx = _conv3x3_plain(g, jnp.flip(kernel, (0, 1)).swapaxes(2, 3))
    # Kernel gradient: one (Cin × N) @ (N × Cout) matmul per tap, one tap at a time (a loop keeps a single shifted
    # copy of the input alive instead of nine).
    b, h, w, cin = x.shape
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    g2 = g.reshape(-1, g.shape[-1])

    def tap(t, dk):
        shifted = jax.lax.dynamic_slice(xp, (0, t // 3, t % 3, 0), (b, h, w, cin)).reshape(-1, cin)
        return dk.at[t].set(jax.lax.dot_general(shifted, g2, (((0,), (0,)), ((), ()))))

    dk = jax.lax.fori_loop(0, 9, tap, jnp.zeros((9, cin, g.shape[-1]), g.dtype))
    return dx, dk.reshape(kernel.shape)


conv3x3_nobias.defvjp(_conv3x3_fwd, _conv3x3_bwd)
conv3x3_nobias = hand_vjp(conv3x3_nobias)
