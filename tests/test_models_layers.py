"""models.layers and models.ops: the layers with a faster formulation against the plain one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import models
from darswin_jax.models import darswin_unet as du
from darswin_jax.models import ops
from darswin_jax.models.layers import BatchNorm

# ---------------------------------------------------------------------------------------------------------------
# Layers with a faster formulation, against the plain one


@pytest.mark.slow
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


@pytest.mark.slow
def test_conv3x3_custom_gradient_equals_autodiff():
    x = jax.random.normal(jax.random.key(0), (2, 16, 16, 8))
    w = jax.random.normal(jax.random.key(1), (3, 3, 8, 8)) * 0.2
    f = lambda conv: lambda x, w: jnp.sum(jnp.sin(conv(x, w)))  # noqa: E731
    ours = jax.grad(f(ops.conv3x3_nobias), argnums=(0, 1))(x, w)
    plain = jax.grad(f(ops._conv3x3_plain), argnums=(0, 1))(x, w)
    for a, b in zip(ours, plain, strict=True):
        # Each entry sums 72-1152 products of entries up to ~20 in float32: a near-zero sum keeps an absolute
        # rounding error of ~1e-6 of the largest entry, which the two summation orders place differently.
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * float(np.abs(b).max()))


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


@pytest.mark.parametrize("shape", [(1,), (7,), (24, 25), (2, 3, 100), (4, 4, 3, 16)])
def test_initialisers_draw_exactly_the_per_shape_numbers(shape):
    """Drawn at a power-of-two size and cut on the host, the initialisers give jax.random's own draw of the shape
    to the bit (the published init's distributions: timm's trunc_normal, PyTorch's conv and kaiming defaults)."""
    from darswin_jax.models.layers import conv_uniform, kaiming_normal, trunc_normal

    key = jax.random.key(11)
    normal = jax.random.normal(key, shape, jnp.float32)
    want = {
        "trunc_normal": jnp.clip(normal * 1.5, -2.0, 2.0),  # std 1.5: the ±2 bounds cut some
        "kaiming_normal": normal * np.sqrt(2.0 / 9),
        "conv_uniform": jax.random.uniform(key, shape, jnp.float32, -1 / 3, 1 / 3),
    }
    got = {
        "trunc_normal": trunc_normal(key, shape, 1.5),
        "kaiming_normal": kaiming_normal(key, shape, 9),
        "conv_uniform": conv_uniform(key, shape, 9),
    }
    for name, value in got.items():
        assert isinstance(value, jax.Array) and value.shape == shape and value.dtype == jnp.float32, name
        np.testing.assert_array_equal(np.asarray(value), np.asarray(want[name]), err_msg=name)
    if np.prod(shape) >= 600:  # 18 % beyond ±2 before the cut
        assert float(jnp.max(jnp.abs(got["trunc_normal"]))) == 2.0
    rbg = jax.random.key(11, impl="rbg")  # another PRNG (whose numbers may depend on the shape drawn): its own draw
    np.testing.assert_array_equal(np.asarray(conv_uniform(rbg, shape, 9)),
                                  np.asarray(jax.random.uniform(rbg, shape, jnp.float32, -1 / 3, 1 / 3)))  # fmt: skip
    traced = jax.jit(lambda k: trunc_normal(k, shape, 1.5))(key)  # traced: jax.random's draw itself
    np.testing.assert_allclose(np.asarray(traced), np.asarray(want["trunc_normal"]), rtol=0, atol=1e-6)
