"""The plain-autodiff switch: every hand-written backward rule against JAX's autodiff of the same forward.

The whole model's gradients in train mode (drop path on, BatchNorm on batch statistics) must agree under both, on a
two-stage version of the default config (the per-pixel head over the polar cells, the token-grid convolutions), so
that a defect in a rule (layers, the stage scan, the fused final expansion, the head's BatchNorm and ReLU) shows up
here. The published head's 3x3 convolution is checked alone in test_models_layers.py, the k-NN mean's in test_knn.py;
the deeper stages' geometries (windows as large as their grid, the shift a no-op) stage by stage in
test_models_swin.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import darswin_jax as dj
from darswin_jax import autodiff, models
from darswin_jax.models import ops
from darswin_jax.train import silog_loss

TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}


def _batch(batch=2, seed=0):
    rng = np.random.default_rng(seed)
    image = jnp.asarray(rng.normal(size=(batch, 64, 64, 3)), jnp.float32)
    xi = jnp.asarray(rng.uniform(0.0, 1.0, batch), jnp.float32)
    table = jax.vmap(dj.knn_table)(xi)
    target = jnp.asarray(rng.uniform(0.5, 7.5, (batch, 64, 64)), jnp.float32)
    mask = jnp.asarray(rng.uniform(size=(batch, 64, 64)) < 0.9)
    return image, xi, table, target, mask


def _train_mode_grads(config):
    model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
    model.train()
    image, xi, table, target, mask = _batch()

    def loss(m):
        return silog_loss(m(image, xi, table), target, mask)

    value, grads = nnx.jit(nnx.value_and_grad(loss))(model)
    return float(value), {jax.tree_util.keystr(p): np.asarray(g) for p, g in jax.tree_util.tree_leaves_with_path(grads)}


@pytest.mark.slow
def test_hand_written_rules_match_plain_autodiff_in_train_mode():
    """The shipped model's whole gradient, drop path on, with and without the hand-written rules. It holds every rule
    but the published head's 3x3 convolution, which test_models_layers.py checks against autodiff alone."""
    # drop_path_rate raised so that several blocks actually drop a sample of the batch of 2
    loss_hand, hand = _train_mode_grads(models.get_config("default", drop_path_rate=0.5, **TWO_STAGES))
    loss_plain, plain = _train_mode_grads(
        models.get_config("default", drop_path_rate=0.5, hand_vjp=False, **TWO_STAGES)
    )
    assert loss_hand == pytest.approx(loss_plain, rel=1e-6)
    assert hand.keys() == plain.keys()
    scale = max(np.abs(g).max() for g in plain.values())
    assert scale > 1e-3
    for key in plain:
        a, b = hand[key], plain[key]
        # Relative to the leaf; an absolute floor for leaves whose exact gradient is 0 (a conv bias before BatchNorm)
        tol = 2e-3 * np.abs(b).max() + 1e-6 * scale
        assert np.abs(a - b).max() <= tol, (key, np.abs(a - b).max(), np.abs(b).max())


def test_switch_selects_the_plain_forward_and_restores(monkeypatch):
    @jax.custom_vjp
    def double_grad_square(x):
        return x * x

    def fwd(x):
        return x * x, x

    def bwd(x, g):  # deliberately twice the true gradient, so the test sees which rule ran
        return (4.0 * x * g,)

    double_grad_square.defvjp(fwd, bwd)
    f = autodiff.hand_vjp(double_grad_square)
    x = jnp.asarray(3.0)
    assert float(jax.grad(f)(x)) == 12.0
    with autodiff.plain_autodiff():
        assert autodiff.use_plain_autodiff()
        assert float(jax.grad(f)(x)) == 6.0
        with autodiff.plain_autodiff(False):
            assert float(jax.grad(f)(x)) == 12.0
        assert float(f(x)) == 9.0
    assert not autodiff.use_plain_autodiff()
    assert ops.layer_norm.rule is not ops.layer_norm
    monkeypatch.setenv(autodiff.ENV_VAR, "1")
    assert autodiff.use_plain_autodiff()
    assert float(jax.grad(f)(x)) == 6.0
    monkeypatch.setenv(autodiff.ENV_VAR, "yes please")
    with pytest.raises(ValueError, match=autodiff.ENV_VAR):
        autodiff.use_plain_autodiff()


@pytest.mark.slow
@pytest.mark.parametrize("cls", ["DarSwinUnet", "DarSwinClassifier"])
def test_models_honour_hand_vjp(cls, monkeypatch):
    """Every fused op asks `use_plain_autodiff` while it is traced: False under hand_vjp=True, True under False."""
    seen = []
    real = autodiff.use_plain_autodiff
    monkeypatch.setattr(autodiff, "use_plain_autodiff", lambda: seen.append(real()) or seen[-1])
    image, xi, table, *_ = _batch()
    for hand in (True, False):
        seen.clear()
        model = getattr(models, cls)(models.get_config("tiny", hand_vjp=hand), rngs=nnx.Rngs(0))
        args = (image, xi, table) if cls == "DarSwinUnet" else (image, xi)
        model.eval()
        nnx.eval_shape(lambda m, a=args: m(*a), model)  # tracing is what asks: no need to run it
        assert seen and all(v is (not hand) for v in seen), (hand, seen[:5])
