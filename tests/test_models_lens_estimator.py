"""The lens estimator (darswin_jax.models.lens_estimator): its output, that no lens goes in, the polar grid's taps
against a closed form, exact invariance to turning the camera on the polar grid, a short fit, and its configs."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from darswin_jax.models.io import MODELS, build_model, model_task
from darswin_jax.models.lens_estimator import LensEstimator, _polar_taps, estimator_config

SMALL = {"widths": (8, 16), "hidden": 8, "image_size": 16}


def _model(**overrides):
    return LensEstimator(estimator_config("default", **{**SMALL, **overrides}), rngs=nnx.Rngs(0))


@pytest.mark.parametrize("polar", [None, (8, 16)], ids=["cartesian", "polar"])
def test_output_is_one_xi_per_image_and_ignores_the_lens(polar):
    model = _model(polar=polar)
    model.eval()
    image = np.random.default_rng(0).normal(size=(3, 16, 16, 3)).astype(np.float32)
    out = model(image, jnp.zeros(3))
    assert out.shape == (3,) and np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_array_equal(out, model(image, jnp.full(3, 2.5)))
    np.testing.assert_array_equal(out, model(image))
    with pytest.raises(ValueError, match=r"image must be \(B, 16, 16, 3\)"):
        model(image[:, :8])


def test_polar_taps_sample_a_linear_image_exactly():
    # Bilinear interpolation reproduces an affine image exactly: f(x, y) = 2x − 3y + 1 on the [-1, 1] pixel grid.
    size, rings, azimuths = 16, 6, 12
    t = np.linspace(-1.0, 1.0, size)
    image = 2 * t[None, :] - 3 * t[:, None] + 1  # rows are y, columns x
    idx, w = _polar_taps(size, rings, azimuths)
    got = (image.ravel()[idx] * w).sum(axis=1).reshape(rings, azimuths)
    rho = (np.arange(rings) + 0.5) / rings
    phi = 2 * np.pi * np.arange(azimuths) / azimuths
    want = 2 * rho[:, None] * np.cos(phi) - 3 * rho[:, None] * np.sin(phi) + 1
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)


def test_the_polar_estimator_is_invariant_to_turning_the_camera():
    # A quarter turn of the image is a shift of the azimuths by a quarter (16 azimuths: 4 samples), which circular
    # convolutions and the mean over azimuth do not see.
    model = _model(polar=(8, 16))
    model.eval()
    image = np.random.default_rng(1).normal(size=(2, 16, 16, 3)).astype(np.float32)
    turned = np.rot90(image, k=1, axes=(1, 2)).copy()
    np.testing.assert_allclose(model(turned), model(image), rtol=1e-5, atol=1e-6)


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
    assert estimator_config("default", polar=[32, 64]).polar == (32, 64)  # JSON lists become tuples
    with pytest.raises(ValueError, match="unknown config"):
        estimator_config("huge")
    with pytest.raises(ValueError, match="unknown LensEstimatorConfig field"):
        estimator_config("default", embed_dim=8)
    with pytest.raises(ValueError, match="divisible by 2"):
        estimator_config("default", image_size=60)
    with pytest.raises(ValueError, match="polar must be"):
        estimator_config("default", polar=(30, 64))
    with pytest.raises(ValueError, match="positive"):
        estimator_config("default", hidden=0)


def test_gradients_are_finite():
    model = _model(polar=(8, 16))
    image = jnp.asarray(np.random.default_rng(3).normal(size=(2, 16, 16, 3)), jnp.float32)
    grads = nnx.grad(lambda m: jnp.sum(m(image)))(model)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
