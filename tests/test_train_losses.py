"""The SILog loss (darswin_jax.train.losses) against the authors' PyTorch values (tests/golden/loss_metrics.npz)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax.train.losses import silog_loss


@pytest.mark.parametrize("layout", ["bhw", "bhw1"])
def test_silog_loss_matches_golden_batch_pooled(lm, layout, as_layout):
    pred, target, mask = (as_layout(lm[k], layout) for k in ("pred", "target", "mask"))
    loss = silog_loss(pred, target, mask)
    assert loss.shape == () and loss.dtype == jnp.float32
    np.testing.assert_allclose(float(loss), float(lm["mde_loss"]), rtol=2e-6)
    # Pooled over the batch, not a mean of per-image losses (which would be 0.2845 here).
    per_image = [float(silog_loss(pred[i : i + 1], target[i : i + 1], mask[i : i + 1])) for i in range(4)]
    np.testing.assert_allclose(per_image, lm["mde_loss_per_image"], rtol=2e-6)
    assert abs(np.mean(per_image) - float(loss)) > 1e-3


def test_silog_loss_under_jit_and_its_gradient_is_finite(lm):
    pred, target, mask = (lm[k] for k in ("pred", "target", "mask"))
    loss, grad = jax.jit(jax.value_and_grad(silog_loss))(pred, target, mask)
    np.testing.assert_allclose(float(loss), float(lm["mde_loss"]), rtol=2e-6)
    grad = np.asarray(grad)
    assert np.isfinite(grad).all()
    valid = mask & (target > 0)
    assert np.all(grad[~valid] == 0) and np.abs(grad[valid]).max() > 0
    # Against central finite differences in float64 of the closed form, at a few valid pixels.
    idx = np.argwhere(valid)[:: valid.sum() // 5][:5]
    p64, t64 = pred.astype(np.float64), target.astype(np.float64)

    def closed(p):
        d = np.log(t64[valid]) - np.log(p[valid])
        return np.sqrt(np.mean(d**2) - 0.85 * np.mean(d) ** 2)

    for b, r, c in idx:
        e = np.zeros_like(p64)
        e[b, r, c] = 1e-4
        fd = (closed(p64 + e) - closed(p64 - e)) / 2e-4
        np.testing.assert_allclose(grad[b, r, c], fd, rtol=1e-3, atol=1e-9)


@pytest.mark.slow
def test_silog_loss_without_valid_pixels_is_zero_with_zero_gradient():
    pred = jnp.full((2, 8, 8), 3.0)
    for target, mask in [
        (jnp.zeros((2, 8, 8)), jnp.ones((2, 8, 8), bool)),  # no depth anywhere
        (jnp.full((2, 8, 8), 2.0), jnp.zeros((2, 8, 8), bool)),  # nothing valid
    ]:
        loss, grad = jax.value_and_grad(silog_loss)(pred, target, mask)
        assert float(loss) == 0.0 and np.all(np.asarray(grad) == 0)


def test_silog_loss_perfect_prediction_has_finite_gradient():
    target = jnp.linspace(0.5, 7.5, 2 * 8 * 8).reshape(2, 8, 8)
    loss, grad = jax.value_and_grad(silog_loss)(target, target, jnp.ones((2, 8, 8), bool))
    assert float(loss) == 0.0 and np.isfinite(np.asarray(grad)).all()


def test_silog_loss_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="one shape"):
        silog_loss(jnp.ones((2, 8, 8)), jnp.ones((2, 8, 7)), jnp.ones((2, 8, 8), bool))
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        silog_loss(jnp.ones((2, 8, 8, 3)), jnp.ones((2, 8, 8, 3)), jnp.ones((2, 8, 8, 3), bool))
