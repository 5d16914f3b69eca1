"""The compiled eval-mode forward (darswin_jax.train.inference): the process-wide memory release is opt-in by size."""

import numpy as np
import pytest

from darswin_jax import lens
from darswin_jax.models.io import build_model
from darswin_jax.train import inference, loop

OVERRIDES = {"depths": (2, 2), "num_heads": (1, 1)}
CNN = {"widths": (8, 16, 32)}


@pytest.mark.parametrize("release_memory,expected", [(None, False), (False, False), (True, True)])
def test_release_memory_only_when_asked_or_large(monkeypatch, release_memory, expected):
    calls = []
    monkeypatch.setattr(inference, "release_unused_memory", lambda **kw: calls.append(kw))
    model, config = build_model("darswin-unet", "tiny", OVERRIDES, seed=0)
    p = inference.Predictor(model, "darswin-unet", config, release_memory=release_memory)
    assert p.release_memory is expected  # the tiny model is far below RELEASE_MEMORY_MIN_BYTES
    assert calls == ([{"clear_jax_caches": True}] if expected else [])


@pytest.mark.slow
def test_trainer_passes_release_memory_to_its_compile_and_optimiser_state(monkeypatch):
    calls = []
    monkeypatch.setattr(inference, "release_unused_memory", lambda **kw: calls.append(("init", kw)))
    monkeypatch.setattr(loop, "release_unused_memory", lambda **kw: calls.append(("loop", kw)))
    # The smallest CNN: where the Trainer releases memory does not depend on the model (a fifth of the compile).
    model, config = build_model("cnn-unet", "tiny", CNN, seed=0)
    t = loop.Trainer(model, "cnn-unet", config, release_memory=False)
    rng = np.random.default_rng(0)
    s = config.image_size
    batch = {
        "image": rng.normal(size=(2, s, s, 3)).astype(np.float32),
        "depth": rng.uniform(1, 8, size=(2, s, s)).astype(np.float32),
        "mask": np.ones((2, s, s), bool),
        "xi": np.array([0.2, 0.7], np.float32),
    }
    assert np.isfinite(float(t.step(batch)))
    assert calls == []
    model, config = build_model("cnn-unet", "tiny", CNN, seed=0)  # the first Trainer donated its arrays
    t2 = loop.Trainer(model, "cnn-unet", config, release_memory=True)
    t2.step(batch)
    assert [where for where, _ in calls] == ["init", "loop", "loop"]  # after init, after compiling, after the state


@pytest.mark.slow
def test_predict_takes_a_lens_batch():
    model, config = build_model("darswin-unet", "tiny", OVERRIDES, seed=0)
    p = inference.Predictor(model, "darswin-unet", config, predict_batch=2)
    s = config.image_size
    image = np.random.default_rng(0).normal(size=(3, s, s, 3)).astype(np.float32)  # chunks of 2, the last padded
    xi = np.array([0.2, 0.5, 0.9], np.float32)
    # The lens' parameters are chunked, padded and sharded like ξ: the unified lens predicts exactly what ξ does.
    np.testing.assert_array_equal(p.predict(image, lens.UnifiedLens(xi)), p.predict(image, xi))
    with pytest.raises(ValueError, match=r"the lens must have shape \(3,\)"):
        p.predict(image, lens.UnifiedLens(xi[:2]))
    # A lens without parameters serves every image (its one table broadcast): equidistant is zero Kannala-Brandt.
    zero = np.zeros(3, np.float32)
    np.testing.assert_allclose(
        p.predict(image, lens.Equidistant()), p.predict(image, lens.KannalaBrandt(zero, zero, zero, zero)), rtol=1e-5
    )


@pytest.mark.slow
def test_evaluate_test_set_scores_exactly_the_first_n_images():
    model, config = build_model("darswin-unet", "tiny", OVERRIDES, seed=0)
    p = inference.Predictor(model, "darswin-unet", config, predict_batch=2)
    s, n = config.image_size, 5
    rng = np.random.default_rng(1)
    test = {
        "image": rng.normal(size=(n, s, s, 3)).astype(np.float32),
        "depth": rng.uniform(0.5, 7.0, (n, s, s)).astype(np.float32),
        "mask": np.ones((n, s, s), bool),
        "xi": np.full(n, 0.6, np.float32),
    }
    first3 = {k: v[:3] for k, v in test.items()}
    # Batches of 2 over the first 3 images: the last batch holds one image, not two.
    got = inference.evaluate_test_set(p, test, batch_size=2, num_images=3)
    assert got == pytest.approx(inference.evaluate_batches(p, [first3]), rel=1e-6)
    assert got != pytest.approx(inference.evaluate_test_set(p, test, batch_size=2, num_images=4), rel=1e-6)
    # A set of another lens family carries no ξ: its lens is every image's, and it must be given.
    no_xi = {k: v for k, v in test.items() if k != "xi"}
    with pytest.raises(ValueError, match="needs its lens"):
        inference.evaluate_test_set(p, no_xi)
    unified = inference.evaluate_test_set(p, no_xi, batch_size=2, num_images=3, curve=lens.UnifiedLens(0.6))
    assert unified == pytest.approx(got, rel=1e-6)
