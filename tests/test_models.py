"""DarSwin-Unet modules: shapes, exactness of the skipped work, fused expansion, modes, jit/vmap, gradients.

Golden end-to-end parity with the published PyTorch model is in test_convert.py.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import knn, lens, models
from darswin_jax.models import darswin_unet as du
from darswin_jax.models import ops, swin
from darswin_jax.models.config import REMOVED_FIELDS, stage_geometry
from darswin_jax.models.layers import BatchNorm

# A two-stage tiny model: for properties of one part (the head, the embedding, a stage's option), half the compile.
TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}


def _inputs(batch, seed=0, size=64):
    rng = np.random.default_rng(seed)
    image = jnp.asarray(rng.normal(size=(batch, size, size, 3)).astype(np.float32))
    xi = jnp.asarray(rng.uniform(0, 1, batch).astype(np.float32))
    table = jnp.asarray(rng.integers(0, 400 * 256, (batch, size * size, 4)).astype(np.int32))
    return image, xi, table


@pytest.fixture(scope="module")
def golden(golden_dir):
    with np.load(golden_dir / "model_small.npz") as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------------------------------------------
# Configurations


def test_paper_parameter_count_matches_published(golden_dir):
    expected = json.loads((golden_dir / "model_full_params.json").read_text())["total_parameters"]
    model = nnx.eval_shape(lambda: models.DarSwinUnet(models.get_config("paper"), rngs=nnx.Rngs(0)))
    assert models.count_params(model) == expected == 84_406_272


def test_get_config_overrides_and_errors():
    cfg = models.get_config("small", embed_dim=48, depths=[2, 2, 4, 2], num_heads=(1, 2, 3, 6))
    assert (cfg.embed_dim, cfg.depths, cfg.num_heads) == (48, (2, 2, 4, 2), (1, 2, 3, 6))
    with pytest.raises(ValueError, match="unknown ModelConfig field"):
        models.get_config("tiny", embed=3)
    with pytest.raises(ValueError, match="unknown model config"):
        models.get_config("huge")
    with pytest.raises(ValueError, match="even number of blocks"):
        models.get_config("tiny", depths=(2, 3, 2, 2))
    with pytest.raises(ValueError, match="not divisible by num_heads"):
        models.get_config("tiny", num_heads=(3, 1, 2, 4))
    with pytest.raises(ValueError, match="azimuth_cuts"):
        models.get_config("tiny", azimuth_cuts=48)
    assert models.get_config("tiny", remat=[0, 2]).remat == (0, 2)  # a JSON list from --override
    for bad in ((4,), "all", (0.5,)):
        with pytest.raises(ValueError, match="ModelConfig.remat"):
            models.get_config("tiny", remat=bad)


@pytest.mark.parametrize("field", sorted(REMOVED_FIELDS))
def test_removed_fields_load_from_old_runs_at_their_old_default_only(field):
    from darswin_jax.models.io import model_config

    default = REMOVED_FIELDS[field]
    with pytest.raises(ValueError, match="unknown ModelConfig field"):
        models.get_config("tiny", **{field: default})
    # An old run.json's overrides (JSON: a list for a tuple) with the field at its old default load without it.
    old = {"head_kernel": 1, field: list(default) if isinstance(default, tuple) else default}
    assert model_config("darswin-unet", "tiny", old) == models.get_config("tiny", head_kernel=1)
    assert field in old  # the caller's dict is left alone
    message = rf"ModelConfig.{field} was removed \(it measured level or worse, docs/training.md\); `git checkout a41ef"
    with pytest.raises(ValueError, match=message):
        model_config("darswin-unet", "tiny", {field: 7})  # any other value


def test_an_old_run_with_a_removed_field_at_its_default_loads(tmp_path):
    from darswin_jax.models.io import load_run, save_model

    model = models.DarSwinUnet(models.get_config("tiny", **TWO_STAGES), rngs=nnx.Rngs(0))
    workdir = save_model(model, tmp_path / "run", base="tiny")
    run = json.loads((workdir / "run.json").read_text())
    run["overrides"].update({field: default for field, default in REMOVED_FIELDS.items()})
    (workdir / "run.json").write_text(json.dumps(run))
    loaded, config, _, _ = load_run(workdir)
    assert config == model.config
    params = [jax.tree.leaves(nnx.state(m, nnx.Param)) for m in (loaded, model)]
    for a, b in zip(*params, strict=True):
        np.testing.assert_array_equal(a, b)


def test_stage_geometry_published_rules():
    cfg = models.get_config("paper")
    geos = [stage_geometry(cfg, i) for i in range(4)]
    assert [g.grid for g in geos] == [(16, 64), (16, 16), (16, 4), (16, 1)]
    assert [g.window for g in geos] == [(1, 16), (1, 16), (4, 4), (16, 1)]
    assert [g.shift for g in geos] == [(1, 4), (1, 4), (1, 4), (4, 1)]
    assert [(g.rows_azimuth, g.rows_radial) for g in geos] == [(31, 1), (31, 1), (7, 7), (1, 31)]
    # Only the real rolls are executed: azimuth 4 in stages 0/1, radial 1 in stage 2, radial 4 in stage 3.
    assert [swin.executed_shift(g) for g in geos] == [(0, 4), (0, 4), (1, 0), (4, 0)]


# ---------------------------------------------------------------------------------------------------------------
# Shapes at every stage, several sizes (abstract evaluation, nothing compiled)


@pytest.mark.parametrize(
    "name,overrides",
    [("tiny", {}), ("small", {}), ("tiny", {"embed_dim": 24, "num_heads": (1, 2, 3, 6)}),
     ("tiny", {"window_size": (2, 8), "depths": (2, 4, 2, 2)}),
     ("tiny", {"depths": (2, 2, 2), "num_heads": (1, 1, 2)})],
)  # fmt: skip
def test_shapes_at_every_stage(name, overrides):
    cfg = models.get_config(name, **overrides)
    model = nnx.eval_shape(lambda: models.DarSwinUnet(cfg, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(model)

    def run(state, image, xi, table):
        inter = {}
        out = nnx.merge(graphdef, state)(image, xi, table, intermediates=inter)
        return out, inter

    out, inter = jax.eval_shape(run, state, *_inputs(3))
    n, c, h = cfg.num_stages, cfg.embed_dim, cfg.radius_cuts
    widths = [cfg.azimuth_cuts // 4**i for i in range(n)]
    assert out.shape == (3, 64, 64) and out.dtype == jnp.float32
    assert inter["after_patch_embed"].shape == (3, h * widths[0], c)
    for i in range(n - 1):
        assert inter[f"encoder_stage{i}"].shape == (3, h * widths[i + 1], c * 2 ** (i + 1))
    assert inter[f"encoder_stage{n - 1}"].shape == inter["bottleneck"].shape == (3, h * widths[-1], c * 2 ** (n - 1))
    for j in range(1, n):
        s = n - 1 - j
        assert inter[f"decoder_concat_linear{j}"].shape == (3, h * widths[s], c * 2**s)
    assert inter["decoder_output"].shape == (3, h * widths[0], c)
    assert inter["after_knn"].shape == (3, 64, 64, c)
    assert inter["logits"].shape == (3, 64, 64)


def test_classifier_shapes():
    cfg = models.get_config("tiny", num_classes=10)
    model = nnx.eval_shape(lambda: models.DarSwinClassifier(cfg, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(model)
    image, xi, _ = _inputs(2)
    out = jax.eval_shape(lambda s, i, x: nnx.merge(graphdef, s)(i, x), state, image, xi)
    assert out.shape == (2, 10)
    # The classifier's encoder has exactly the U-Net encoder's parameter tree (pre-training transfers).
    unet = nnx.eval_shape(lambda: models.DarSwinUnet(cfg, rngs=nnx.Rngs(0)))
    shapes = lambda m: jax.tree.map(lambda v: v.shape, nnx.to_pure_dict(nnx.state(m.encoder, nnx.Param)))  # noqa: E731
    assert shapes(model) == shapes(unet)


def test_bad_inputs_raise_clear_errors():
    cfg = models.get_config("tiny")
    model = nnx.eval_shape(lambda: models.DarSwinUnet(cfg, rngs=nnx.Rngs(0)))
    image, xi, table = _inputs(2)
    with pytest.raises(ValueError, match="image must have shape"):
        model(image[:, :32], xi, table)
    with pytest.raises(ValueError, match="the lens must have shape"):
        model(image, xi[:1], table)
    with pytest.raises(ValueError, match="knn_idx must have shape"):
        model(image, xi, table[:, :100])
    with pytest.raises(ValueError, match="integer"):
        model(image, xi, table.astype(jnp.float32))
    with pytest.raises(ValueError, match=r"knn_idx values must be flat sample indices in \[0, 102400\)"):
        model(image, xi, table.at[0, 0, 0].set(102400))
    with pytest.raises(ValueError):
        model(image, xi.at[0].set(-0.5), table)


# ---------------------------------------------------------------------------------------------------------------
# The work we skip is exactly the work that changes nothing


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
        np.testing.assert_allclose(jax.grad(lambda v: jnp.sum(jnp.sin(fused(v)) * w))(x),  # noqa: B023
                                   jax.grad(lambda v: jnp.sum(jnp.sin(plain(v)) * w))(x), rtol=1e-5, atol=1e-6)  # noqa: B023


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
# Layers with a faster formulation, against the plain one


def test_patch_embed_composite_equals_two_convs():
    cfg = models.get_config("small")
    embed = du.PatchEmbed(cfg, rngs=nnx.Rngs(3))
    polar = jax.random.normal(jax.random.key(0), (2, 400, 256, 3))
    x = du._strided_patch_conv(polar, embed.proj1_kernel[...], embed.proj1_bias[...])
    x = du._strided_patch_conv(x, embed.proj2_kernel[...], embed.proj2_bias[...])
    # and the strided einsum against XLA's convolution
    lax1 = jax.lax.conv_general_dilated(polar, embed.proj1_kernel[...], (5, 2), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC")) + embed.proj1_bias[...]  # fmt: skip
    np.testing.assert_allclose(du._strided_patch_conv(polar, embed.proj1_kernel[...], embed.proj1_bias[...]), lax1,
                               atol=1e-5)  # fmt: skip
    expected = embed.norm(x.reshape(2, -1, cfg.embed_dim))
    np.testing.assert_allclose(embed(polar), expected, atol=2e-5)


def test_conv3x3_custom_gradient_equals_autodiff():
    x = jax.random.normal(jax.random.key(0), (2, 16, 16, 8))
    w = jax.random.normal(jax.random.key(1), (3, 3, 8, 8)) * 0.2
    f = lambda conv: lambda x, w: jnp.sum(jnp.sin(conv(x, w)))  # noqa: E731
    ours = jax.grad(f(ops.conv3x3_nobias), argnums=(0, 1))(x, w)
    plain = jax.grad(f(ops._conv3x3_plain), argnums=(0, 1))(x, w)
    for a, b in zip(ours, plain, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_batchnorm_follows_pytorch_semantics():
    bn = BatchNorm(3, eps=0.5, momentum=0.1, init_scale=2.0)
    x = np.random.default_rng(0).normal(2.0, 3.0, (4, 5, 5, 3)).astype(np.float32)
    y = bn(jnp.asarray(x))
    flat = x.reshape(-1, 3)
    np.testing.assert_allclose(y, 2.0 * (x - flat.mean(0)) / np.sqrt(flat.var(0) + 0.5), atol=1e-5)
    np.testing.assert_allclose(bn.mean[...], 0.1 * flat.mean(0), rtol=1e-5)
    np.testing.assert_allclose(bn.var[...], 0.9 + 0.1 * flat.var(0, ddof=1), rtol=1e-5)  # unbiased, as torch
    bn.use_running_average = True
    np.testing.assert_allclose(bn(jnp.asarray(x)), 2.0 * (x - bn.mean[...]) / np.sqrt(bn.var[...] + 0.5), atol=1e-5)


# ---------------------------------------------------------------------------------------------------------------
# The fused final expansion equals the published full expansion


@pytest.fixture(scope="module")
def expansion():
    cfg = models.get_config("small", fused_tile=64)
    module = du.FinalExpansion(cfg, rngs=nnx.Rngs(5))
    module.norm.scale[...] = 1 + 0.1 * jax.random.normal(jax.random.key(1), (cfg.embed_dim,))
    module.norm.bias[...] = 0.1 * jax.random.normal(jax.random.key(2), (cfg.embed_dim,))
    return module


def test_fused_expansion_equals_full(expansion, golden):
    tokens = jax.random.normal(jax.random.key(0), (2, 1024, 32))
    rng = np.random.default_rng(0)
    tables = {
        "golden": golden["cl"],
        "random": rng.integers(0, 102400, (2, 4096, 4)).astype(np.int32),
        "one_sample": np.full((2, 4096, 4), 102399, np.int32),  # one group holding every pair (many tiles)
    }
    fused = jax.jit(expansion.fused)
    full = jax.jit(expansion.full)
    for name, table in tables.items():
        a, b = fused(tokens, jnp.asarray(table)), full(tokens, jnp.asarray(table))
        assert a.shape == (2, 4096, 32)
        np.testing.assert_allclose(a, b, atol=1e-5, err_msg=name)


def test_fused_expansion_gradients_equal_full(expansion, golden):
    tokens = jax.random.normal(jax.random.key(3), (2, 1024, 32))
    graphdef, state = nnx.split(expansion)
    weights = jax.random.normal(jax.random.key(4), (2, 4096, 32))

    def loss(state, tokens, how):
        return jnp.sum(getattr(nnx.merge(graphdef, state), how)(tokens, jnp.asarray(golden["cl"])) * weights)

    g_fused = jax.jit(jax.grad(lambda s, t: loss(s, t, "fused"), argnums=(0, 1)))(state, tokens)
    g_full = jax.jit(jax.grad(lambda s, t: loss(s, t, "full"), argnums=(0, 1)))(state, tokens)
    for a, b in zip(jax.tree.leaves(g_fused), jax.tree.leaves(g_full), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))


# ---------------------------------------------------------------------------------------------------------------
# Whole model: jit, vmap, one trace for every ξ, train/eval modes, gradients


@pytest.fixture(scope="module")
def tiny():
    model = models.DarSwinUnet(models.get_config("tiny", drop_path_rate=0.5), rngs=nnx.Rngs(params=0, dropout=1))
    model.eval()
    return model


def test_jit_vmap_and_no_retrace_across_xi(tiny):
    graphdef, params, rest = nnx.split(tiny, nnx.Param, ...)
    traces = []

    @jax.jit
    def forward(params, rest, image, xi, table):
        traces.append(1)
        return nnx.merge(graphdef, params, rest, copy=True)(image, xi, table)

    image, _, table = _inputs(2, seed=1)
    outs = [forward(params, rest, image, jnp.asarray([x, 1 - x], jnp.float32), table) for x in (0.0, 0.37, 1.0)]
    assert len(traces) == 1
    assert not np.allclose(outs[0], outs[1])  # ξ reaches the sampling
    assert all(np.all((o > 0) & (o < 8)) for o in outs)
    # vmap over single examples gives the batched result
    xi = jnp.asarray([0.37, 0.63], jnp.float32)
    single = jax.jit(jax.vmap(lambda i, x, t: forward(params, rest, i[None], x[None], t[None])[0]))
    np.testing.assert_allclose(single(image, xi, table), outs[1], atol=1e-5)


def test_lens_batches_are_traced_inputs(tiny):
    image, xi, _ = _inputs(2, seed=4)
    # The unified lens as a lens object samples exactly what its ξ does.
    np.testing.assert_array_equal(tiny.encoder.sample(image, lens.UnifiedLens(xi)), tiny.encoder.sample(image, xi))
    graphdef, params, rest = nnx.split(tiny, nnx.Param, ...)
    traces = []

    @jax.jit
    def forward(params, rest, image, curve, table):
        traces.append(1)
        return nnx.merge(graphdef, params, rest, copy=True)(image, curve, table)

    def kb(k1):
        zero = jnp.zeros(2, jnp.float32)
        return lens.KannalaBrandt(jnp.asarray([k1, -k1], jnp.float32), zero, zero, zero)

    outs = [forward(params, rest, image, kb(k1), jax.vmap(knn.knn_table)(kb(k1))) for k1 in (0.0, 0.05)]
    assert len(traces) == 1  # one compilation for every lens of the family
    assert not np.allclose(outs[0], outs[1])  # the coefficients reach the sampling
    assert all(np.all((o > 0) & (o < 8)) for o in outs)
    # A lens without parameters is every image's lens: equidistant is Kannala-Brandt with zero coefficients.
    table = jnp.broadcast_to(knn.knn_table(lens.Equidistant()), (2, *knn.knn_table(0.5).shape))
    np.testing.assert_allclose(
        tiny(image, lens.Equidistant(), table), forward(params, rest, image, kb(0.0), table), rtol=1e-5, atol=1e-5
    )
    with pytest.raises(ValueError, match=r"the lens must have shape \(2,\)"):
        tiny(image, lens.KannalaBrandt(*(jnp.zeros(3),) * 4), _inputs(2)[2])
    with pytest.raises(ValueError, match="folds at theta"):
        tiny(image, lens.KannalaBrandt(jnp.asarray([-0.3, 0.0]), *(jnp.zeros(2),) * 3), _inputs(2)[2])


def test_eval_is_deterministic(tiny):
    image, xi, table = _inputs(2, seed=2)
    graphdef, params, rest = nnx.split(tiny, nnx.Param, ...)

    @jax.jit
    def forward(params, rest, image, xi, table):
        model = nnx.merge(graphdef, params, rest, copy=True)
        out = model(image, xi, table)
        return out, nnx.state(model, nnx.Not(nnx.Param))

    out1, rest1 = forward(params, rest, image, xi, table)
    out2, _ = forward(params, rest1, image, xi, table)
    np.testing.assert_array_equal(out1, out2)  # eval: no drop path, running BatchNorm statistics
    stats = lambda r: jax.tree.leaves(nnx.to_pure_dict(r)["head"])  # noqa: E731
    for a, b in zip(stats(rest), stats(rest1), strict=True):
        np.testing.assert_array_equal(a, b)



def test_train_mode_gradients_finite_dead_tables_zero_stochastic_depth():
    # drop path 0.1 (tiny's default): rare enough that no parameter loses every gradient path in this seeded draw
    model = models.DarSwinUnet(models.get_config("tiny"), rngs=nnx.Rngs(params=0, dropout=1))
    model.train()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    image, xi, table = _inputs(2, seed=3)
    depth = jnp.asarray(np.random.default_rng(0).uniform(0.5, 8, (2, 64, 64)).astype(np.float32))

    @jax.jit
    def grad(params, rest):
        def loss(p):
            model = nnx.merge(graphdef, p, rest, copy=True)
            pred = model(image, xi, table)
            d = jnp.log(depth) - jnp.log(pred)
            return jnp.sqrt(jnp.mean(d**2) - 0.85 * jnp.mean(d) ** 2), nnx.state(model, nnx.Not(nnx.Param))

        return jax.value_and_grad(loss, has_aux=True)(params)

    (value, rest1), grads = grad(params, rest)
    assert np.isfinite(value)
    (value2, _), _ = grad(params, rest1)
    assert value2 != value  # a fresh drop-path draw per step (the RNG state advances)
    assert not np.allclose(nnx.to_pure_dict(rest1)["head"]["bn0"]["mean"], 0.0)  # batch statistics updated
    flat = {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(grads)}
    assert all(np.all(np.isfinite(v)) for v in flat.values())
    # Tables on a window axis of extent 1: radial in stages 0/1 (decoder_stages 1/2), azimuth in stage 3.
    dead_tables = {"['encoder']['stages'][0]": "r", "['encoder']['stages'][1]": "r", "['encoder']['stages'][3]": "p",
                   "['decoder_stages'][1]": "r", "['decoder_stages'][2]": "r"}  # fmt: skip
    dead = [k for k in flat for prefix, axis in dead_tables.items()
            if k.startswith(prefix) and (f"'a_{axis}'" in k or f"'b_{axis}'" in k)]  # fmt: skip
    assert dead and all(np.all(flat[k] == 0) for k in dead)  # softmax-invariant, exactly as in PyTorch
    live = [k for k in flat if k not in dead]
    assert [k for k in live if not np.any(flat[k] != 0)] == []


def test_layer_norm_gradients_equal_autodiff():
    from darswin_jax.models.ops import layer_norm

    x = jax.random.normal(jax.random.key(0), (3, 5, 24)) * 2 + 1
    s = 1 + 0.1 * jax.random.normal(jax.random.key(1), (24,))
    b = 0.1 * jax.random.normal(jax.random.key(2), (24,))
    w = jax.random.normal(jax.random.key(3), (3, 5, 24))

    def plain_ln(x, s, b):
        c = x - x.mean(-1, keepdims=True)
        return c / jnp.sqrt((c * c).mean(-1, keepdims=True) + 1e-5) * s + b

    f = lambda ln: lambda x, s, b: jnp.sum(jnp.sin(ln(x, s, b)) * w)  # noqa: E731
    ours = jax.grad(f(lambda x, s, b: layer_norm(x, s, b, 1e-5)), argnums=(0, 1, 2))(x, s, b)
    ref = jax.grad(f(plain_ln), argnums=(0, 1, 2))(x, s, b)
    for a, r in zip(ours, ref, strict=True):
        np.testing.assert_allclose(a, r, rtol=1e-5, atol=1e-5)


def test_scan_blocks_equals_scan_autodiff_with_stochastic_depth():
    """ops.scan_blocks (its own residual and gradient buffers) against autodiff of the same lax.scan: values and
    gradients of the input and every stacked parameter, with per-block keys, rates and parities as aux inputs and
    a custom-VJP layer whose residual is the block's own kernel (re-sliced in the backward, not stacked)."""
    from darswin_jax.models.layers import drop_path
    from darswin_jax.models.ops import linear, ln_mlp, scan_blocks

    depth, d = 5, 16
    keys = jax.random.split(jax.random.key(0), 8)
    params = {
        "w": jax.random.normal(keys[0], (depth, d, d)) * 0.3,
        "b": jax.random.normal(keys[1], (depth, d)) * 0.1,
        "s": 1 + 0.1 * jax.random.normal(keys[2], (depth, d)),
        "w1": jax.random.normal(keys[3], (depth, d, 4 * d)) * 0.3,
        "w2": jax.random.normal(keys[4], (depth, 4 * d, d)) * 0.3,
    }
    aux = (jnp.arange(depth) % 2 == 1, jnp.linspace(0.0, 0.5, depth), jax.random.split(keys[5], depth))
    x = jax.random.normal(keys[6], (4, 7, d))
    w = jax.random.normal(keys[7], x.shape)

    def block(x, p, a):
        odd, rate, key = a
        h = linear(jnp.tanh(x), p["w"], p["b"])
        h = jax.lax.select_n(odd, h, jnp.roll(h, 1, axis=1))
        x = x + drop_path(h, rate, key)
        zeros = jnp.zeros((4 * d,))
        return x + ln_mlp(x, p["s"], p["b"], p["w1"], zeros, p["w2"], p["b"] * 2, 1e-5)

    def ours(x, params):
        return jnp.sum(scan_blocks(block, x, params, aux) * w)

    def reference(x, params):
        return jnp.sum(jax.lax.scan(lambda c, xs: (block(c, *xs), None), x, (params, aux))[0] * w)

    (v1, g1), (v2, g2) = (jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(x, params) for f in (ours, reference))
    np.testing.assert_allclose(v1, v2, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(b))))
    assert float(jnp.max(jnp.abs(g1[1]["w"]))) > 0
    # Without differentiation it is the plain scan, and under jax.vmap it maps like any function.
    np.testing.assert_allclose(scan_blocks(block, x, params, aux), jax.lax.scan(
        lambda c, xs: (block(c, *xs), None), x, (params, aux))[0], rtol=1e-6, atol=1e-6)  # fmt: skip


def test_recomputed_stages_give_the_same_gradients():
    """Recomputing stages in the backward (the default recomputes stage 0 and its decoder mirror; True: every
    stage) changes no result: loss and every parameter gradient equal the keep-everything model's, drop path on.
    Two stages: recomputation is per stage, and these hold a recomputed and a kept one of each side."""
    from darswin_jax.train.losses import silog_loss

    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.normal(size=(2, 64, 64, 3)).astype(np.float32))
    xi = jnp.asarray([0.3, 0.8], jnp.float32)
    table = jnp.asarray(rng.integers(0, 102400, (2, 4096, 4)).astype(np.int32))
    depth = jnp.asarray(rng.uniform(0.5, 8, (2, 64, 64)).astype(np.float32))
    grads = []
    for r in (False, (0,), True):
        config = models.get_config("tiny", remat=r, **TWO_STAGES)
        model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
        assert [s.remat for s in model.encoder.stages] == [config.remat_stage(i) for i in range(2)]
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)

        def loss(p, graphdef=graphdef, rest=rest):
            return silog_loss(nnx.merge(graphdef, p, rest, copy=True)(image, xi, table), depth, depth > 0)

        grads.append(jax.jit(jax.value_and_grad(loss))(params))
    v1, g1 = grads[0]
    for v2, g2 in grads[1:]:
        np.testing.assert_allclose(v2, v1, rtol=1e-6)
        for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 + 1e-4 * float(jnp.max(jnp.abs(a))))


# ---------------------------------------------------------------------------------------------------------------
# The per-pixel head and decoding from given samples


def test_pointwise_head_depends_only_on_each_pixels_knn_features():
    """head_kernel=1: permuting the pixels of the k-NN table permutes the depth map the same way (eval mode), so
    a pixel's depth is a function of its neighbours' features alone; the published 3x3 head mixes pixels."""
    image, xi, table = _inputs(2, seed=3)
    perm = np.random.default_rng(0).permutation(64 * 64)
    for kernel, pointwise in ((1, True), (3, False)):
        config = models.get_config("tiny", head_kernel=kernel, **TWO_STAGES)  # the head is all that matters here
        model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
        model.eval()
        out = np.asarray(model(image, xi, table)).reshape(2, -1)
        shuffled = np.asarray(model(image, xi, table[:, perm])).reshape(2, -1)
        if pointwise:
            np.testing.assert_allclose(shuffled, out[:, perm], rtol=1e-5, atol=1e-6)
        else:
            assert np.abs(shuffled - out[:, perm]).max() > 1e-3
    assert model.head.conv0_kernel.shape == (3, 3, 16, 16)
    with pytest.raises(ValueError, match="head_kernel"):
        models.get_config("tiny", head_kernel=5)


def test_from_polar_of_the_images_own_samples_is_the_forward():
    from darswin_jax import sampling

    cfg = models.get_config("tiny", head_kernel=1, **TWO_STAGES)
    model = models.DarSwinUnet(cfg, rngs=nnx.Rngs(params=0, dropout=1))
    model.eval()
    image, xi, table = _inputs(2, seed=4)
    polar = jax.vmap(lambda im, x: sampling.sample_polar(im, x, impl="xla", **cfg.grid_options()))(image, xi)
    np.testing.assert_array_equal(model.from_polar(polar, xi, table), model(image, xi, table))
    with pytest.raises(ValueError, match="polar must have shape"):
        model.from_polar(polar[:, :-1], xi, table)


# ---------------------------------------------------------------------------------------------------------------
# Samples per patch from two different kernels (the k-NN ablation's 8 x 4, 4 x 4, ...)


def test_samples_per_patch_is_the_product_of_the_two_kernels():
    assert models.get_config("paper").patch_kernels == ((5, 2), (5, 2))
    assert models.get_config("paper").samples_per_patch == (25, 4)
    cfg = models.get_config("tiny", patch_kernel=[4, 2], patch_kernel2=[2, 2])  # lists, as from run.json
    assert cfg.patch_kernel2 == (2, 2) and cfg.samples_per_patch == (8, 4)
    assert cfg.grid_options()["samples_per_patch"] == (8, 4)
    assert models.get_config("tiny", patch_kernel=(2, 2)).samples_per_patch == (4, 4)
    for bad in ((0, 2), (2,), (2, 2, 2), "4x2"):
        with pytest.raises(ValueError, match=r"ModelConfig.patch_kernel2 must be two positive ints"):
            models.get_config("tiny", patch_kernel2=bad)
    with pytest.raises(ValueError, match=r"ModelConfig.patch_kernel must be two positive ints \(radial, azimuth\)"):
        models.get_config("tiny", patch_kernel=(4, 0))


@pytest.mark.parametrize("kernels", [((4, 2), (2, 2)), ((2, 1), (3, 4))])
def test_unequal_patch_kernels_embed_expand_and_unproject_consistently(kernels):
    k1, k2 = kernels
    # two stages: the kernels shape only the embedding, the final expansion and the k-NN grid
    cfg = models.get_config("tiny", patch_kernel=k1, patch_kernel2=k2, fused_tile=64, **TWO_STAGES)
    rings, azimuths = 16 * k1[0] * k2[0], 64 * k1[1] * k2[1]
    polar = jax.random.normal(jax.random.key(0), (2, rings, azimuths, 3))
    conv = lambda x, w, b: jax.lax.conv_general_dilated(  # noqa: E731
        x, w, w.shape[:2], "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) + b  # fmt: skip
    embed = du.PatchEmbed(cfg, rngs=nnx.Rngs(3))
    assert embed.proj1_kernel.shape[:2] == k1 and embed.proj2_kernel.shape[:2] == k2
    x = conv(polar, embed.proj1_kernel[...], embed.proj1_bias[...])
    x = conv(x, embed.proj2_kernel[...], embed.proj2_bias[...])
    np.testing.assert_allclose(embed(polar), embed.norm(x.reshape(2, -1, 16)), atol=2e-5)

    expansion = du.FinalExpansion(cfg, rngs=nnx.Rngs(5))
    assert expansion.n_kernel.shape[:2] == k2 and expansion.m_kernel.shape[:2] == k1  # the embedding mirrored
    tokens = jax.random.normal(jax.random.key(1), (2, 1024, 16))
    # the full path against XLA's transposed convolutions (kernel = stride: each output from one input; lax's
    # fractionally strided correlation needs the kernel flipped to be PyTorch's ConvTranspose2d)
    tconv = lambda x, w, b: jax.lax.conv_transpose(  # noqa: E731
        x, w[::-1, ::-1], w.shape[:2], "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) + b  # fmt: skip
    y = tconv(tokens.reshape(2, 16, 64, 16), expansion.n_kernel[...], expansion.n_bias[...])
    y = tconv(y, expansion.m_kernel[...], expansion.m_bias[...])
    assert y.shape == (2, rings, azimuths, 16)
    np.testing.assert_allclose(expansion.full_samples(tokens), expansion.norm(y.reshape(2, -1, 16)), atol=2e-5)
    xi = jnp.asarray([0.25, 0.9])
    table = jax.vmap(lambda x: knn.knn_table(x, **cfg.grid_options()))(xi)
    assert int(table.max()) < rings * azimuths and int(table.max()) > rings * azimuths * 0.9
    np.testing.assert_allclose(jax.jit(expansion.fused)(tokens, table), expansion.full(tokens, table), atol=1e-5)
    graphdef, state = nnx.split(expansion)
    weights = jax.random.normal(jax.random.key(4), (2, 4096, 16))
    grads = [
        jax.jit(jax.grad(lambda s, t, how=how: jnp.sum(getattr(nnx.merge(graphdef, s), how)(t, table) * weights),
                         argnums=(0, 1)))(state, tokens)
        for how in ("fused", "full")
    ]  # fmt: skip
    for a, b in zip(*(jax.tree.leaves(g) for g in grads), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))

    model = models.DarSwinUnet(cfg, rngs=nnx.Rngs(params=0, dropout=1))
    model.eval()
    image, _, _ = _inputs(2, seed=2)
    depth = model(image, xi, table)
    assert depth.shape == (2, 64, 64) and bool(jnp.all(jnp.isfinite(depth)))
    from darswin_jax import sampling

    polar = jax.vmap(lambda im, x: sampling.sample_polar(im, x, impl="xla", **cfg.grid_options()))(image, xi)
    assert polar.shape == (2, rings, azimuths, 3)
    np.testing.assert_array_equal(model.from_polar(polar, xi, table), depth)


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
