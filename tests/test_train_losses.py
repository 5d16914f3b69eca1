"""Loss, metrics and optimiser against the authors' PyTorch values (tests/golden loss_metrics.npz, sgd_poly.npz)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from darswin_jax.train import depth_metrics, make_optimizer, mean_metrics, poly_schedule, silog_loss

GOLDEN_NAMES = {"d1": "delta1", "d2": "delta2", "d3": "delta3"}


@pytest.fixture(scope="module")
def lm(golden_dir):
    return dict(np.load(golden_dir / "loss_metrics.npz"))


@pytest.fixture(scope="module")
def sgd(golden_dir):
    return dict(np.load(golden_dir / "sgd_poly.npz"))


def nchw_to(x, layout):
    return x[:, 0] if layout == "bhw" else x.transpose(0, 2, 3, 1)


@pytest.mark.parametrize("layout", ["bhw", "bhw1"])
def test_silog_loss_matches_golden_batch_pooled(lm, layout):
    pred, target, mask = (nchw_to(lm[k], layout) for k in ("pred", "target", "mask"))
    loss = silog_loss(pred, target, mask)
    assert loss.shape == () and loss.dtype == jnp.float32
    np.testing.assert_allclose(float(loss), float(lm["mde_loss"]), rtol=2e-6)
    # Pooled over the batch, not a mean of per-image losses (which would be 0.2845 here).
    per_image = [float(silog_loss(pred[i : i + 1], target[i : i + 1], mask[i : i + 1])) for i in range(4)]
    np.testing.assert_allclose(per_image, lm["mde_loss_per_image"], rtol=2e-6)
    assert abs(np.mean(per_image) - float(loss)) > 1e-3


def test_silog_loss_under_jit_and_its_gradient_is_finite(lm):
    pred, target, mask = (nchw_to(lm[k], "bhw") for k in ("pred", "target", "mask"))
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


@pytest.mark.parametrize("layout", ["bhw", "bhw1"])
def test_depth_metrics_match_golden_per_image(lm, layout):
    pred, target, mask = (nchw_to(lm[k], layout) for k in ("pred", "target", "mask"))
    m = jax.jit(depth_metrics)(pred, target, mask)
    np.testing.assert_array_equal(np.asarray(m["n_valid"]), lm["n_valid"])
    for j, name in enumerate(lm["metric_names"].tolist()):
        key = GOLDEN_NAMES.get(name, name)
        assert m[key].shape == (4,)
        np.testing.assert_allclose(np.asarray(m[key]), lm["metrics_per_image"][:, j], rtol=2e-6, atol=1e-7)
    means = mean_metrics(m)
    for j, name in enumerate(lm["metric_names"].tolist()):
        np.testing.assert_allclose(means[GOLDEN_NAMES.get(name, name)], lm["metrics_mean"][j], rtol=2e-6)
    assert means["n_images"] == 4


def test_delta_thresholds_are_strict():
    target = jnp.ones((1, 1, 4))
    # ratios exactly 1.25 (not counted by δ1), just below, and 1.25² exactly, 1/1.25 just below.
    pred = jnp.array([[[1.25, 1.2499, 1.5625, 1 / 1.2499]]], jnp.float32)
    m = depth_metrics(pred, target, jnp.ones((1, 1, 4), bool))
    ratio = np.maximum(np.asarray(pred, np.float32), 1 / np.asarray(pred, np.float32))
    assert float(m["delta1"][0]) == pytest.approx(np.mean(ratio < np.float32(1.25)))
    assert float(m["delta1"][0]) == pytest.approx(0.5)


def test_metrics_skip_images_without_valid_pixels(lm):
    pred, target, mask = (nchw_to(lm[k], "bhw").copy() for k in ("pred", "target", "mask"))
    mask[1] = False
    m = depth_metrics(pred, target, mask)
    assert int(m["n_valid"][1]) == 0 and np.isnan(float(m["abs_rel"][1]))
    means = mean_metrics(m)
    keep = [0, 2, 3]
    np.testing.assert_allclose(means["abs_rel"], lm["metrics_per_image"][keep, 3].mean(), rtol=2e-6)
    assert means["n_images"] == 3


def test_sgd_poly_matches_torch_trajectory(sgd):
    max_it = int(sgd["max_iterations"])
    tx = make_optimizer(max_it)
    w = jnp.asarray(sgd["w0"])
    state = tx.init(w)
    step = jax.jit(lambda g, s, w: tx.update(g, s, w))
    schedule = poly_schedule(max_it)
    for t in range(len(sgd["grads"])):
        np.testing.assert_allclose(float(schedule(t)), sgd["lr"][t], rtol=1e-6)
        np.testing.assert_allclose(float(schedule(t + 1)), sgd["lr_set_after_step"][t], rtol=1e-6)
        updates, state = step(jnp.asarray(sgd["grads"][t]), state, w)
        w = optax.apply_updates(w, updates)
        np.testing.assert_allclose(np.asarray(w), sgd["w"][t], rtol=1e-6, atol=1e-7)


def test_sgd_poly_hyperparameters_match_golden_defaults(sgd):
    # The defaults are the published ones; weight decay and momentum change the trajectory.
    assert float(sgd["base_lr"]) == 0.01 and float(sgd["momentum"]) == 0.9
    assert float(sgd["weight_decay"]) == 1e-4
    w0, g = jnp.asarray(sgd["w0"]), jnp.asarray(sgd["grads"][0])
    tx = make_optimizer(20, weight_decay=0.0)
    u, _ = tx.update(g, tx.init(w0), w0)
    np.testing.assert_allclose(np.asarray(u), -0.01 * np.asarray(g), rtol=1e-6)
    with pytest.raises(ValueError, match="max_steps"):
        make_optimizer(0)


def test_warmup_schedule_rises_linearly_then_decays_as_poly():
    from darswin_jax.train.optim import make_schedule

    s = make_schedule(100, base_lr=0.05, warmup_steps=20)
    lrs = np.array([float(s(t)) for t in range(101)])
    np.testing.assert_allclose(lrs[:20], 0.05 * np.arange(1, 21) / 20, rtol=1e-6)
    # after the warm-up: 0.05 · (1 − (t − 19)/81)^0.9, reaching 0 after the last step
    t = np.arange(19, 101)
    np.testing.assert_allclose(lrs[19:], 0.05 * (1 - (t - 19) / 81) ** 0.9, rtol=1e-5, atol=1e-9)
    assert lrs[99] > 0 and lrs[100] == 0
    # warmup_steps = 0 is exactly the published schedule
    p, q = make_schedule(50), poly_schedule(50)
    assert [float(p(t)) for t in range(52)] == [float(q(t)) for t in range(52)]
    for bad in (-1, 100, 150):
        with pytest.raises(ValueError, match="warmup_steps"):
            make_schedule(100, warmup_steps=bad)


def test_adamw_option_is_optax_adamw_and_unknown_optimizers_are_refused(sgd):
    w0, g = jnp.asarray(sgd["w0"]), jnp.asarray(sgd["grads"][:3])
    tx = make_optimizer(10, base_lr=1e-3, optimizer="adamw", weight_decay=1e-2)
    ref = optax.adamw(poly_schedule(10, base_lr=1e-3), weight_decay=1e-2)
    w, wr, s, sr = w0, w0, tx.init(w0), ref.init(w0)
    for t in range(3):
        u, s = tx.update(g[t], s, w)
        ur, sr = ref.update(g[t], sr, wr)
        w, wr = optax.apply_updates(w, u), optax.apply_updates(wr, ur)
    np.testing.assert_allclose(np.asarray(w), np.asarray(wr), rtol=1e-6)
    assert not np.allclose(np.asarray(w), np.asarray(w0))
    with pytest.raises(ValueError, match="unknown optimizer 'lion'"):
        make_optimizer(10, optimizer="lion")
