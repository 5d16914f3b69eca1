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


def test_a_run_json_of_the_removed_encoder_lr_scale_loads_only_at_1(tmp_path):
    import json

    from darswin_jax.rundir import RunConfig, load_run_config

    run = RunConfig(xi_range=(0.5, 0.7)).to_json()
    (tmp_path / "run.json").write_text(json.dumps({**run, "encoder_lr_scale": 1.0}))
    assert load_run_config(tmp_path) == RunConfig(xi_range=(0.5, 0.7))
    (tmp_path / "run.json").write_text(json.dumps({**run, "encoder_lr_scale": 0.3}))
    with pytest.raises(ValueError, match=r"encoder_lr_scale = 0.3: that option was removed; `git checkout a41ef73`"):
        load_run_config(tmp_path)
