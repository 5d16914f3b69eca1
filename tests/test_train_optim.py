"""The optimiser and schedule (darswin_jax.train.optim) against the authors' PyTorch trajectory
(tests/golden/sgd_poly.npz)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from darswin_jax.train.optim import make_optimizer, poly_schedule


@pytest.fixture(scope="module")
def sgd(golden_dir):
    return dict(np.load(golden_dir / "sgd_poly.npz"))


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


@pytest.mark.parametrize("optimizer", ["adamw", "sgd"])
def test_field_lr_scale_equals_a_separate_optimiser_at_the_scaled_rate(optimizer):
    """lr_scales (("encoder", s),) trains the encoder exactly as the same optimiser at s × the schedule would, and
    the rest as the unscaled one; s = 0 freezes the encoder."""
    k = jax.random.split(jax.random.key(0), 4)
    params = {"encoder": {"w": jax.random.normal(k[0], (4, 3))}, "head": {"w": jax.random.normal(k[1], (3,))}}
    grads = [jax.tree.map(lambda x, i=i: jax.random.normal(jax.random.fold_in(k[2], i), x.shape), params)
             for i in range(4)]  # fmt: skip

    def reference(scale):
        schedule = poly_schedule(10, base_lr=1e-2)
        if optimizer == "adamw":
            return optax.adamw(lambda t: scale * schedule(t), weight_decay=1e-2)
        return optax.chain(optax.add_decayed_weights(1e-2), optax.sgd(lambda t: scale * schedule(t), momentum=0.9))

    for scale in (0.3, 0.0):
        tx = make_optimizer(10, base_lr=1e-2, optimizer=optimizer, weight_decay=1e-2, lr_scales=(("encoder", scale),))
        refs = {"encoder": reference(scale), "head": reference(1.0)}
        w, state = params, tx.init(params)
        wr = dict(params)
        sr = {f: refs[f].init(params[f]) for f in refs}
        for g in grads:
            u, state = tx.update(g, state, w)
            w = optax.apply_updates(w, u)
            for f in refs:
                ur, sr[f] = refs[f].update(g[f], sr[f], wr[f])
                wr[f] = optax.apply_updates(wr[f], ur)
        for f in refs:
            np.testing.assert_allclose(np.asarray(w[f]["w"]), np.asarray(wr[f]["w"]), rtol=1e-6, atol=1e-7)
        assert not np.allclose(np.asarray(w["head"]["w"]), np.asarray(params["head"]["w"]))
        moved = not np.array_equal(np.asarray(w["encoder"]["w"]), np.asarray(params["encoder"]["w"]))
        assert moved == (scale > 0)


def test_field_lr_scales_are_checked_and_leave_the_plain_state_alone():
    params = {"encoder": {"w": jnp.ones(3)}, "head": {"w": jnp.ones(2)}}
    plain = make_optimizer(10, optimizer="adamw")
    assert jax.tree.structure(make_optimizer(10, optimizer="adamw", lr_scales=()).init(params)) == jax.tree.structure(
        plain.init(params)
    )  # earlier runs' checkpoints restore
    named = r"no parameters under \['encodr'\]; the model's fields are \['encoder', 'head'\]"
    with pytest.raises(ValueError, match=named):
        make_optimizer(10, lr_scales=(("encodr", 0.5),)).init(params)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="learning-rate factor of 'encoder' must be finite and >= 0"):
            make_optimizer(10, lr_scales=(("encoder", bad),))


@pytest.mark.parametrize(
    "name, field", [("darswin-unet", "encoder"), ("cnn-unet", "down"), ("swin-upernet", "encoder")]
)
def test_trainer_encoder_lr_scale_scales_exactly_the_pre_trained_encoder(name, field):
    """On a real model's parameter tree, --encoder-lr-scale 0 leaves every encoder weight (the field a pre-training
    initialises) unmoved and moves the rest."""
    from flax import nnx

    from darswin_jax.models.io import build_model, encoder_field
    from darswin_jax.train.cli import quick_defaults
    from darswin_jax.train.loop import Trainer

    recipe = quick_defaults("tiny", name)
    model, config = build_model(name, recipe["config"], recipe["overrides"], seed=0)
    assert encoder_field(name) == field and hasattr(model, field)
    trainer = Trainer(model, name, config, max_steps=10, optimizer="adamw", encoder_lr_scale=0.0)
    assert trainer.spec.lr_scales == ((field, 0.0),)
    assert Trainer(model, name, config, max_steps=10).spec.lr_scales == ()
    params = nnx.split(model, nnx.Param, ...)[1]
    grads = jax.tree.map(jnp.ones_like, params)
    tx = trainer.spec.optimizer()
    updates, _ = tx.update(grads, tx.init(params), params)
    for path, u in jax.tree_util.tree_leaves_with_path(updates):
        assert (float(jnp.abs(u).max()) == 0.0) == (path[0].key == field), path
