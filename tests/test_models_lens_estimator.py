"""The lens estimator (darswin_jax.models.lens_estimator): its output, that no lens goes in, its features, a short
fit, its gradients and its configs."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from darswin_jax import plumb
from darswin_jax.models.io import MODELS, build_model, model_task
from darswin_jax.models.lens_estimator import LensEstimator, estimator_config, lens_features

SMALL = {"image_size": 32, "edges": 64, "edge_sigma": 1.0, "ring_sigmas": (1.0,), "rings": 3, "hidden": 8,
         "candidates": (0.0, 0.5, 1.0, 2.0)}  # fmt: skip


def _model(**overrides):
    return LensEstimator(estimator_config("default", **{**SMALL, **overrides}), rngs=nnx.Rngs(0))


def test_output_is_one_xi_per_image_and_ignores_the_lens():
    model = _model()
    model.eval()
    image = np.random.default_rng(0).normal(size=(3, 32, 32, 3)).astype(np.float32)
    # compiled: eager, the features dispatch a few hundred operations one by one
    with_lens, without = nnx.jit(lambda m, x, l: m(x, l)), nnx.jit(lambda m, x: m(x))
    out = with_lens(model, image, jnp.zeros(3))
    assert out.shape == (3,) and np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_array_equal(out, with_lens(model, image, jnp.full(3, 2.5)))
    np.testing.assert_array_equal(out, without(model, image))
    with pytest.raises(ValueError, match=r"image must be \(B, 32, 32, 3\)"):
        model(image[:, :8])


@pytest.mark.slow
def test_a_short_fit_learns_the_targets_of_a_fixed_batch():
    model = _model()
    rng = np.random.default_rng(2)
    image = rng.normal(size=(8, 32, 32, 3)).astype(np.float32)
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
    assert isinstance(model, LensEstimator) and config.image_size == 48
    assert estimator_config("default").image_size == 256
    assert estimator_config("default", ring_sigmas=[1, 2]).ring_sigmas == (1, 2)  # JSON lists become tuples
    with pytest.raises(ValueError, match="unknown config"):
        estimator_config("huge")
    with pytest.raises(ValueError, match="unknown LensEstimatorConfig field"):
        estimator_config("default", embed_dim=8)
    with pytest.raises(ValueError, match="too small for a blur of 4.0 px"):
        estimator_config("default", image_size=60, edges=100)
    with pytest.raises(ValueError, match="exceeds"):
        estimator_config("default", image_size=64, ring_sigmas=(1.0,))
    with pytest.raises(ValueError, match="positive"):
        estimator_config("default", hidden=0)
    with pytest.raises(ValueError, match="increasing"):
        estimator_config("default", candidates=(1.0, 0.5))


def test_the_features_are_the_plumb_line_cost_and_the_ring_statistics():
    config = estimator_config("default", **SMALL)
    gray = jnp.asarray(np.random.default_rng(4).normal(size=(32, 32)), jnp.float32)
    feats = np.asarray(jax.jit(lambda g: lens_features(g, config))(gray))

    @jax.jit
    def cost_of(gray):
        edges = plumb.edge_elements(gray, sigma=1.0, count=64)
        return plumb.edge_curvature_cost(edges, config.candidates, fov_deg=config.fov_deg, tau=config.tau)

    cost = np.asarray(cost_of(gray))
    np.testing.assert_allclose(feats[:4], (cost - cost.min()) / (cost.max() - cost.min() + 1e-6), atol=1e-6)
    assert feats[:4].min() == 0 and feats[:4].max() == pytest.approx(1, abs=1e-4)
    rings = jax.jit(lambda g: plumb.ring_orientation(g, sigma=1.0, rings=3))(gray)
    np.testing.assert_allclose(feats[4:], rings, rtol=1e-6)


def test_gradients_are_finite():
    model = _model()
    image = jnp.asarray(np.random.default_rng(3).normal(size=(2, 32, 32, 3)), jnp.float32)
    grads = nnx.jit(nnx.grad(lambda m: jnp.sum(m(image))))(model)  # compiled: eager autodiff dispatches op by op
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
