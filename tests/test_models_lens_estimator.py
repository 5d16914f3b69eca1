"""The lens estimator (darswin_jax.models.lens_estimator): its output, that no lens goes in, a short fit, its
gradients and its configs."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from darswin_jax.models.io import MODELS, build_model, model_task
from darswin_jax.models.lens_estimator import LensEstimator, estimator_config

SMALL = {"widths": (8, 16), "hidden": 8, "image_size": 16}


def _model(**overrides):
    return LensEstimator(estimator_config("default", **{**SMALL, **overrides}), rngs=nnx.Rngs(0))


def test_output_is_one_xi_per_image_and_ignores_the_lens():
    model = _model()
    model.eval()
    image = np.random.default_rng(0).normal(size=(3, 16, 16, 3)).astype(np.float32)
    out = model(image, jnp.zeros(3))
    assert out.shape == (3,) and np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_array_equal(out, model(image, jnp.full(3, 2.5)))
    np.testing.assert_array_equal(out, model(image))
    with pytest.raises(ValueError, match=r"image must be \(B, 16, 16, 3\)"):
        model(image[:, :8])


@pytest.mark.slow
def test_a_short_fit_learns_the_targets_of_a_fixed_batch():
    model = _model()
    rng = np.random.default_rng(2)
    image = rng.normal(size=(8, 16, 16, 3)).astype(np.float32)
    target = jnp.asarray(rng.uniform(0.0, 3.0, size=8), jnp.float32)
    optimizer = nnx.Optimizer(model, optax.adam(1e-2), wrt=nnx.Param)

    @nnx.jit
    def step(model, optimizer):
        def loss_fn(m):
            return jnp.mean(jnp.abs(m(image) - target))

        loss, grads = nnx.value_and_grad(loss_fn)(model)
        optimizer.update(model, grads)
        return loss

    first = float(step(model, optimizer))
    for _ in range(150):
        last = float(step(model, optimizer))
    assert last < 0.2 * first


def test_registry_and_configs():
    assert model_task("lens-estimator") == "lens" and not MODELS["lens-estimator"].needs_table
    model, config = build_model("lens-estimator", "tiny", {}, seed=0)
    assert isinstance(model, LensEstimator) and config.image_size == 32
    assert estimator_config("default").image_size == 64
    assert estimator_config("default", widths=[8, 16]).widths == (8, 16)  # JSON lists become tuples
    with pytest.raises(ValueError, match="unknown config"):
        estimator_config("huge")
    with pytest.raises(ValueError, match="unknown LensEstimatorConfig field"):
        estimator_config("default", embed_dim=8)
    with pytest.raises(ValueError, match="divisible by 2"):
        estimator_config("default", image_size=60)
    with pytest.raises(ValueError, match="positive"):
        estimator_config("default", hidden=0)


def test_gradients_are_finite():
    model = _model()
    image = jnp.asarray(np.random.default_rng(3).normal(size=(2, 16, 16, 3)), jnp.float32)
    grads = nnx.jit(nnx.grad(lambda m: jnp.sum(m(image))))(model)  # compiled: eager autodiff dispatches op by op
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
