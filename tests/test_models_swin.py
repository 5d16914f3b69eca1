"""models.swin: the work the stages skip is exactly the work that changes nothing, the stage scan's gradients,
window attention and the position convolution against brute force.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import models
from darswin_jax.models import swin
from darswin_jax.models.config import stage_geometry

# ---------------------------------------------------------------------------------------------------------------
# The work we skip is exactly the work that changes nothing


@pytest.mark.slow
@pytest.mark.parametrize("stage", [0, 1, 2, 3])
def test_dropping_constant_bias_tables_is_exact(stage):
    geo = stage_geometry(models.get_config("paper"), stage)
    key = iter(jax.random.split(jax.random.key(stage), 5))
    tables = {
        "a_p": jax.random.normal(next(key), (geo.rows_azimuth, geo.heads)),
        "b_p": jax.random.normal(next(key), (geo.rows_azimuth, geo.heads)),
        "a_r": jax.random.normal(next(key), (geo.rows_radial, geo.heads)),
        "b_r": jax.random.normal(next(key), (geo.rows_radial, geo.heads)),
    }
    kw = dict(radius_cuts=16, theta_max=np.radians(87.5))
    full = swin.relative_bias_tables(tables, geo, dead=True, **kw)
    used = swin.relative_bias_tables(tables, geo, **kw)
    logits = jax.random.normal(next(key), full.shape) * 3
    # Some stages do carry a constant term (a non-trivial check), and softmax removes it.
    np.testing.assert_allclose(jax.nn.softmax(logits + full), jax.nn.softmax(logits + used), atol=2e-7)
    diff = np.asarray(full - used)
    np.testing.assert_allclose(diff, diff[:, :1, :1] * np.ones_like(diff), atol=1e-6)


def _reference_shifted_block(stage, x, geo, theta_max, golden_mask):
    """Second implementation of a shifted block: full published roll, published mask, all bias terms."""
    p = jax.tree.map(lambda a: a[1], stage.block_params())
    return _reference_block(p, x, geo, theta_max, golden_mask)


def _reference_block(p, x, geo, theta_max, mask=None, dead=True):
    """A Swin block in plain jnp (autodiff everywhere): shifted with the full published roll when `mask` is given,
    with the softmax-invariant bias terms unless dead=False."""
    b, length, c = x.shape
    (hh, ww), (wh, wwin), (sh, sw) = geo.grid, geo.window, geo.shift if mask is not None else (0, 0)
    heads, hd = geo.heads, c // geo.heads
    ln = lambda v, s, o: (v - v.mean(-1, keepdims=True)) / jnp.sqrt(v.var(-1, keepdims=True) + 1e-5) * s + o  # noqa: E731
    h = ln(x, p["norm1_scale"], p["norm1_bias"]).reshape(b, hh, ww, c)
    h = jnp.roll(h, (-sh, -sw), axis=(1, 2))
    win = h.reshape(b, hh // wh, wh, ww // wwin, wwin, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, -1, wh * wwin, c)
    qkv = (win @ p["qkv_kernel"] + p["qkv_bias"]).reshape(*win.shape[:3], 3, heads, hd)
    q, k, v = (jnp.moveaxis(qkv[..., i, :, :], -2, 2) for i in range(3))  # [B, nW, heads, T, hd]
    bias = swin.relative_bias_tables(p, geo, radius_cuts=16, theta_max=theta_max, dead=dead)
    logits = q @ jnp.swapaxes(k, -1, -2) / np.sqrt(hd) + bias
    if mask is not None:
        logits = logits + jnp.asarray(mask)[None, :, None]
    out = jnp.moveaxis(jax.nn.softmax(logits) @ v, 2, -2).reshape(*win.shape[:3], c)
    out = out @ p["proj_kernel"] + p["proj_bias"]
    out = out.reshape(b, hh // wh, ww // wwin, wh, wwin, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hh, ww, c)
    x = x + jnp.roll(out, (sh, sw), axis=(1, 2)).reshape(b, length, c)
    mlp = jax.nn.gelu(ln(x, p["norm2_scale"], p["norm2_bias"]) @ p["fc1_kernel"] + p["fc1_bias"], approximate=False)
    return x + mlp @ p["fc2_kernel"] + p["fc2_bias"]


@pytest.mark.slow
@pytest.mark.parametrize("stage", [0, 1, 2, 3])
def test_shifted_block_matches_full_roll_reference(stage, golden):
    """Skipped no-op rolls, dropped dead tables and the re-framed masks against the published procedure, with
    the published masks (golden attn_mask buffers) and random tables on every axis."""
    cfg = models.get_config("small")
    geo = stage_geometry(cfg, stage)
    golden_mask = golden[f"param/swin_unet.layers.{stage}.blocks.1.attn_mask"]
    np.testing.assert_array_equal(swin.shift_window_mask(geo), golden_mask)
    module = swin.SwinStage(
        geo, 2, mlp_ratio=4.0, qkv_bias=True, drop_rates=(0.0, 0.0), layernorm_eps=1e-5, radius_cuts=16,
        theta_max=cfg.theta_max, rngs=nnx.Rngs(stage),
    )  # fmt: skip
    for name in ("a_p", "b_p", "a_r", "b_r"):
        var = getattr(module, name)
        var[...] = jax.random.normal(jax.random.key(len(name) + stage), var.shape) * 0.5
    x = jax.random.normal(jax.random.key(7), (2, geo.grid[0] * geo.grid[1], geo.dim))
    ours = jax.jit(lambda x: module.block(x, 1))(x)
    ref = jax.jit(lambda x: _reference_shifted_block(module, x, geo, cfg.theta_max, golden_mask))(x)
    np.testing.assert_allclose(ours, ref, atol=2e-5)


@pytest.mark.slow
@pytest.mark.parametrize("stage", [0, 2, 3])
def test_stage_scan_gradients_match_plain_autodiff(stage):
    """The scanned stage (parity-selected shift, fused LayerNorm/MLP VJPs, matmul parameter sums) against
    plain-jnp blocks differentiated by JAX: outputs and the gradients of the input and every stacked parameter."""
    cfg = models.get_config("small")
    geo = stage_geometry(cfg, stage)
    module = swin.SwinStage(
        geo, 4, mlp_ratio=4.0, qkv_bias=True, drop_rates=(0.0,) * 4, layernorm_eps=1e-5, radius_cuts=16,
        theta_max=cfg.theta_max, rngs=nnx.Rngs(stage),
    )  # fmt: skip
    keys = iter(jax.random.split(jax.random.key(stage), 32))
    for name in swin._BLOCK_PARAMS:  # random values everywhere (norm scales and biases too)
        var = getattr(module, name)
        var[...] = var[...] + jax.random.normal(next(keys), var.shape) * 0.1
    x = jax.random.normal(next(keys), (2, geo.grid[0] * geo.grid[1], geo.dim))
    w = jax.random.normal(next(keys), x.shape)
    graphdef, params = nnx.split(module)
    mask = swin.shift_window_mask(geo)

    def ours(params, x):
        return jnp.sum(nnx.merge(graphdef, params)(x) * w)

    def reference(params, x):
        stacked = nnx.merge(graphdef, params).block_params()
        for i in range(4):
            p = jax.tree.map(lambda a, i=i: a[i], stacked)
            # dead=False: the dead tables' exact zero gradient (their float noise is checked elsewhere)
            x = _reference_block(p, x, geo, cfg.theta_max, mask if i % 2 else None, dead=False)
        return jnp.sum(x * w)

    (v1, g1), (v2, g2) = (jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(params, x) for f in (ours, reference))
    np.testing.assert_allclose(v1, v2, rtol=1e-5)
    flat1 = dict(jax.tree_util.tree_leaves_with_path(g1))
    flat2 = dict(jax.tree_util.tree_leaves_with_path(g2))
    assert flat1.keys() == flat2.keys()
    for key in flat1:
        ref = np.asarray(flat2[key])
        scale = max(float(np.abs(ref).max()), 1.0)
        np.testing.assert_allclose(flat1[key], ref, atol=2e-5 * scale, err_msg=jax.tree_util.keystr(key))


@pytest.mark.slow
def test_batchnorm_relu_softmax_vjps_equal_autodiff():
    from darswin_jax.models.ops import batch_norm_train, relu, softmax

    keys = iter(jax.random.split(jax.random.key(1), 8))
    x = jax.random.normal(next(keys), (2, 6, 5, 12)) * 3 + 0.5
    s, b = 1 + 0.2 * jax.random.normal(next(keys), (12,)), 0.3 * jax.random.normal(next(keys), (12,))

    def plain_bn(x, s, b, eps, use_relu):
        mean = x.mean((0, 1, 2))
        y = (x - mean) / jnp.sqrt(jnp.square(x - mean).mean((0, 1, 2)) + eps) * s + b
        return jnp.maximum(y, 0) if use_relu else y

    for eps, use_relu in ((1e-5, False), (1e-5, True), (12.0, True)):  # 12 = the published eps (= channels)
        fused = lambda x, s, b: batch_norm_train(x, s, b, eps, use_relu)[0]  # noqa: B023, E731
        plain = lambda x, s, b: plain_bn(x, s, b, eps, use_relu)  # noqa: B023, E731
        y, mean, var = batch_norm_train(x, s, b, eps, use_relu)
        np.testing.assert_allclose(y, plain(x, s, b), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(mean, x.mean((0, 1, 2)), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(var, x.var((0, 1, 2)), rtol=1e-5)
        w = jax.random.normal(next(keys), x.shape)
        ours = jax.grad(lambda *a, f=fused, w=w: jnp.sum(jnp.sin(f(*a)) * w), (0, 1, 2))(x, s, b)
        ref = jax.grad(lambda *a, f=plain, w=w: jnp.sum(jnp.sin(f(*a)) * w), (0, 1, 2))(x, s, b)
        for a, r in zip(ours, ref, strict=True):
            np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-4)
    w = jax.random.normal(next(keys), x.shape)
    for fused, plain in ((relu, jax.nn.relu), (softmax, lambda v: jax.nn.softmax(v, axis=-1))):
        np.testing.assert_allclose(fused(x), plain(x), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(
            jax.grad(lambda v: jnp.sum(jnp.sin(fused(v)) * w))(x),  # noqa: B023
            jax.grad(lambda v: jnp.sum(jnp.sin(plain(v)) * w))(x),  # noqa: B023
            rtol=1e-5,
            atol=1e-6,
        )  # noqa: B023


@pytest.mark.slow
def test_fused_linear_layernorm_mlp_gradients_equal_autodiff():
    from darswin_jax.models.ops import linear, ln_linear, ln_mlp

    keys = iter(jax.random.split(jax.random.key(0), 16))
    x = jax.random.normal(next(keys), (3, 5, 24)) * 2 + 1
    s, b = 1 + 0.1 * jax.random.normal(next(keys), (24,)), 0.1 * jax.random.normal(next(keys), (24,))
    k1, b1 = jax.random.normal(next(keys), (24, 40)) * 0.2, jax.random.normal(next(keys), (40,))
    k2, b2 = jax.random.normal(next(keys), (40, 24)) * 0.2, jax.random.normal(next(keys), (24,))
    ln = lambda v, s, o: (v - v.mean(-1, keepdims=True)) / jnp.sqrt(v.var(-1, keepdims=True) + 1e-5) * s + o  # noqa: E731
    cases = [
        (lambda x, k, c: linear(x, k, c), lambda x, k, c: x @ k + c, (x, k1, b1)),
        (lambda x, s, b, k, c: ln_linear(x, s, b, k, c, 1e-5), lambda x, s, b, k, c: ln(x, s, b) @ k + c,
         (x, s, b, k1, b1)),
        (lambda *a: ln_mlp(*a, 1e-5),
         lambda x, s, b, k1, b1, k2, b2: jax.nn.gelu(ln(x, s, b) @ k1 + b1, approximate=False) @ k2 + b2,
         (x, s, b, k1, b1, k2, b2)),
    ]  # fmt: skip
    for fused, plain, args in cases:
        out = fused(*args)
        np.testing.assert_allclose(out, plain(*args), rtol=1e-5, atol=1e-5)
        w = jax.random.normal(next(keys), out.shape)
        argnums = tuple(range(len(args)))
        ours = jax.jit(jax.grad(lambda *a, f=fused, w=w: jnp.sum(jnp.sin(f(*a)) * w), argnums))(*args)
        ref = jax.jit(jax.grad(lambda *a, f=plain, w=w: jnp.sum(jnp.sin(f(*a)) * w), argnums))(*args)
        for a, r in zip(ours, ref, strict=True):
            np.testing.assert_allclose(a, r, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------------------------------------------
# Window attention against brute force, one window and one query at a time


def _qkv64(module, x, p):
    """LayerNorm + qkv projection of x (B, H·W, C) in float64 → (B, H, W, 3, heads, head dim)."""
    (hh, ww), heads = module.geo.grid, module.geo.heads
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    x = f64(x)
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    h = (x - mu) / np.sqrt(var + module.eps) * f64(p["norm1_scale"]) + f64(p["norm1_bias"])
    qkv = h @ f64(p["qkv_kernel"]) + f64(p["qkv_bias"])
    return qkv.reshape(len(x), hh, ww, 3, heads, module.geo.dim // heads)


def _brute_force_shifted_attention(module, x, p, bias):
    """The shifted block's attention (after the output projection) of x (B, H·W, C), one window and one query at a
    time in float64 on the token grid rolled by −shift: a query attends to the keys of its window that came from
    the same side of the roll's wrap on each axis."""
    geo = module.geo
    (hh, ww), (wh, wa), (sh, sa) = geo.grid, geo.window, geo.shift
    heads, c = geo.heads, geo.dim
    hd = c // heads
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    qkv = _qkv64(module, x, p)
    bias = f64(bias)
    out = np.zeros((len(x), hh, ww, heads, hd))
    for wi in range(hh // wh):
        for wj in range(ww // wa):
            # rolled position (i, j) holds the token from (i + sh, j + sa) mod the grid
            cells = [(wi * wh + a, wj * wa + b) for a in range(wh) for b in range(wa)]
            src = [((i + sh) % hh, (j + sa) % ww) for i, j in cells]
            wrapped = [(i + sh >= hh, j + sa >= ww) for i, j in cells]
            for t, (ti, tj) in enumerate(src):
                allowed = [wrapped[s] == wrapped[t] for s in range(len(cells))]
                for n in range(heads):
                    q = qkv[:, ti, tj, 0, n] * hd**-0.5
                    logits = np.stack([(q * qkv[:, si, sj, 1, n]).sum(-1) + bias[n, t, s]
                                       for s, (si, sj) in enumerate(src)], -1)  # fmt: skip
                    logits = np.where(allowed, logits, -np.inf)
                    w = np.exp(logits - logits.max(-1, keepdims=True))
                    w /= w.sum(-1, keepdims=True)
                    out[:, ti, tj, n] = sum(w[:, s, None] * qkv[:, si, sj, 2, n] for s, (si, sj) in enumerate(src))
    return out.reshape(len(x), hh * ww, c) @ f64(p["proj_kernel"]) + f64(p["proj_bias"])


def _small_stage(geo, seed, **options):
    """A depth-2 SwinStage on `geo` whose parameters all carry large random values (so that the attention is far
    from uniform), and a key iterator for its inputs."""
    module = swin.SwinStage(geo, 2, mlp_ratio=2.0, qkv_bias=True, drop_rates=(0.0, 0.0), layernorm_eps=1e-5,
                            radius_cuts=geo.grid[0], theta_max=1.5, rngs=nnx.Rngs(0), **options)  # fmt: skip
    keys = iter(jax.random.split(jax.random.key(seed), 32))
    for name in (*swin._BLOCK_PARAMS, "pos_kernel", "pos_bias"):
        var = getattr(module, name)
        if var is not None:
            var[...] = var[...] + jax.random.normal(next(keys), var.shape) * 0.5
    return module, keys


@pytest.mark.slow
def test_shifted_attention_against_brute_force():
    geo = swin.StageGeometry(grid=(4, 12), dim=8, heads=2, window=(2, 4), shift=(1, 2), rows_azimuth=7,
                             rows_radial=3)  # fmt: skip
    module, keys = _small_stage(geo, 1)
    x = jax.random.normal(next(keys), (2, 48, 8))
    p = jax.tree.map(lambda a: a[1], module.block_params())
    bias = swin.relative_bias_tables(p, geo, radius_cuts=4, theta_max=1.5)
    ours = jax.jit(lambda x: module._attention(x, p, True, bias))(x)
    np.testing.assert_allclose(ours, _brute_force_shifted_attention(module, x, p, bias), atol=2e-5)


# ---------------------------------------------------------------------------------------------------------------
# Position convolution (pos_conv): a depthwise 3x3 token-grid conv at the start of every stage


@pytest.mark.slow
def test_position_conv_against_brute_force():
    geo = swin.StageGeometry(grid=(3, 8), dim=4, heads=1, window=(1, 4), shift=(1, 1), rows_azimuth=7,
                             rows_radial=1)  # fmt: skip
    module, keys = _small_stage(geo, 5, pos_conv=True)
    assert module.pos_kernel.shape == (3, 3, 4) and module.pos_bias.shape == (4,)
    x = jax.random.normal(next(keys), (2, 24, 4))
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    h = f64(x).reshape(2, 3, 8, 4)
    k, conv = f64(module.pos_kernel[...]), np.zeros_like(h) + f64(module.pos_bias[...])
    for r in range(3):
        for a in range(8):
            for dr in (-1, 0, 1):
                for da in (-1, 0, 1):
                    if 0 <= r + dr < 3:  # the azimuth wraps around; zero beyond the centre and the rim
                        conv[:, r, a] += h[:, r + dr, (a + da) % 8] * k[dr + 1, da + 1]
    ref = (h + conv).reshape(2, 24, 4)
    np.testing.assert_allclose(jax.jit(module.position_conv)(x), ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="pos_conv must be true or false"):
        models.get_config("tiny", pos_conv="yes")
