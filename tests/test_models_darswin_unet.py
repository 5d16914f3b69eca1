"""models.darswin_unet: shapes, the fused final expansion, jit/vmap and modes, gradients, the per-pixel head,
unequal patch kernels.

Golden end-to-end parity with the published PyTorch model is in test_models_convert.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import knn, lens, models
from darswin_jax.models import darswin_unet as du

# A two-stage tiny model: for properties of one part (the head, the embedding, a stage's option), half the compile.
TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}


def _inputs(batch, seed=0, size=64):
    rng = np.random.default_rng(seed)
    image = jnp.asarray(rng.normal(size=(batch, size, size, 3)).astype(np.float32))
    xi = jnp.asarray(rng.uniform(0, 1, batch).astype(np.float32))
    table = jnp.asarray(rng.integers(0, 400 * 256, (batch, size * size, 4)).astype(np.int32))
    return image, xi, table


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
    # One stage has no decoder to expand its bottleneck into (the classifier, encoder only, takes it).
    one = models.get_config("tiny", depths=(2,), num_heads=(1,))
    with pytest.raises(ValueError, match="the encoder-decoder needs at least 2"):
        nnx.eval_shape(lambda: models.DarSwinUnet(one, rngs=nnx.Rngs(0)))
    assert nnx.eval_shape(lambda: models.DarSwinClassifier(one, rngs=nnx.Rngs(0))).config.num_stages == 1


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


@pytest.mark.slow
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
    """Two stages: tracing, lens inputs and determinism do not depend on the depth (a third of the compile)."""
    config = models.get_config("tiny", drop_path_rate=0.5, **TWO_STAGES)
    model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
    model.eval()
    return model


@pytest.mark.slow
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


@pytest.mark.slow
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
    equidistant = nnx.jit(lambda m, x, t: m(x, lens.Equidistant(), t))(tiny, image, table)
    np.testing.assert_allclose(equidistant, forward(params, rest, image, kb(0.0), table), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"the lens must have shape \(2,\)"):
        tiny(image, lens.KannalaBrandt(*(jnp.zeros(3),) * 4), _inputs(2)[2])
    with pytest.raises(ValueError, match="folds at theta"):
        tiny(image, lens.KannalaBrandt(jnp.asarray([-0.3, 0.0]), *(jnp.zeros(2),) * 3), _inputs(2)[2])


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_recomputed_stages_give_the_same_gradients():
    """Recomputing stages in the backward (the default recomputes stage 0 and its decoder mirror; True: every
    stage) changes no result: loss and every parameter gradient equal the keep-everything model's, drop path on.
    Two stages: recomputation is per stage, and the default holds a recomputed and a kept one of each side, so its
    gradients against the keep-everything model's check the recomputed stage's rule; True sets that same per-stage
    switch on every stage (checked on the built model, not compiled a third time)."""
    from darswin_jax.train.losses import silog_loss

    every = models.get_config("tiny", remat=True, **TWO_STAGES)
    every_model = models.DarSwinUnet(every, rngs=nnx.Rngs(params=0, dropout=1))
    stages = [*every_model.encoder.stages, *every_model.decoder_stages]
    assert len(stages) == 3 and all(s.remat is True for s in stages)

    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.normal(size=(2, 64, 64, 3)).astype(np.float32))
    xi = jnp.asarray([0.3, 0.8], jnp.float32)
    table = jnp.asarray(rng.integers(0, 102400, (2, 4096, 4)).astype(np.int32))
    depth = jnp.asarray(rng.uniform(0.5, 8, (2, 64, 64)).astype(np.float32))
    grads = []
    for r in (False, (0,)):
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


@pytest.mark.slow
def test_pointwise_head_depends_only_on_each_pixels_knn_features():
    """head_kernel=1: permuting the pixels of the k-NN table permutes the depth map the same way (eval mode), so
    a pixel's depth is a function of its neighbours' features alone; the published 3x3 head mixes pixels."""
    image, xi, table = _inputs(2, seed=3)
    perm = np.random.default_rng(0).permutation(64 * 64)
    for kernel, pointwise in ((1, True), (3, False)):
        config = models.get_config("tiny", head_kernel=kernel, **TWO_STAGES)  # the head is all that matters here
        model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
        model.eval()
        forward = nnx.jit(lambda m, t: m(image, xi, t))  # one compile per head: the permuted table has its shape
        out = np.asarray(forward(model, table)).reshape(2, -1)
        shuffled = np.asarray(forward(model, table[:, perm])).reshape(2, -1)
        if pointwise:
            np.testing.assert_allclose(shuffled, out[:, perm], rtol=1e-5, atol=1e-6)
        else:
            assert np.abs(shuffled - out[:, perm]).max() > 1e-3
    assert model.head.conv0_kernel.shape == (3, 3, 16, 16)
    with pytest.raises(ValueError, match="head_kernel"):
        models.get_config("tiny", head_kernel=5)


def test_from_polar_refuses_samples_of_another_grid(tiny):
    """from_polar of the image's own samples is the forward: test_unequal_patch_kernels_embed_expand_and_unproject_
    consistently checks it, compiled, for two kernel pairs; here its check of the samples' shape."""
    from darswin_jax import sampling

    cfg = tiny.config
    rings, azimuths = sampling.grid_sizes(cfg.radius_cuts, cfg.azimuth_cuts, cfg.samples_per_patch)
    _, xi, table = _inputs(2, seed=4)
    want = rf"polar must have shape \(B, {rings}, {azimuths}, 3\), got \(2, {rings - 1},"
    with pytest.raises(ValueError, match=want):
        tiny.from_polar(jnp.zeros((2, rings - 1, azimuths, 3)), xi, table)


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


@pytest.mark.slow
# The kernels change only the embedding, the expansion and the grid: the whole model runs on the first pair alone.
@pytest.mark.parametrize(
    "kernels, whole_model", [(((4, 2), (2, 2)), True), (((2, 1), (3, 4)), False)], ids=["kernels0", "kernels1"]
)
def test_unequal_patch_kernels_embed_expand_and_unproject_consistently(kernels, whole_model):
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

    if not whole_model:
        return
    model = models.DarSwinUnet(cfg, rngs=nnx.Rngs(params=0, dropout=1))
    model.eval()
    image, _, _ = _inputs(2, seed=2)
    depth = nnx.jit(lambda m, x, lens_xi, t: m(x, lens_xi, t))(model, image, xi, table)
    assert depth.shape == (2, 64, 64) and bool(jnp.all(jnp.isfinite(depth)))
    from darswin_jax import sampling

    polar = jax.vmap(lambda im, x: sampling.sample_polar(im, x, impl="xla", **cfg.grid_options()))(image, xi)
    assert polar.shape == (2, rings, azimuths, 3)
    from_polar = nnx.jit(lambda m, p, lens_xi, t: m.from_polar(p, lens_xi, t))(model, polar, xi, table)
    np.testing.assert_array_equal(from_polar, depth)
