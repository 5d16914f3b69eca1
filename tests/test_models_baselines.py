"""The Cartesian baselines (darswin_jax.models.baselines): shapes, gradients, a short fit, the undistorting models'
use of the lens, configs and their parameter counts, and train.py / evaluate.py on one of them.

The compiled tests use two-stage versions of the tiny configs (the same code paths, a fraction of the compile
time); the tiny configs themselves are checked abstractly (shapes and parameter counts, no compilation).
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from darswin_jax import data, lens
from darswin_jax.models import count_params
from darswin_jax.models.baseline_config import baseline_config
from darswin_jax.models.io import MODELS, build_model, model_config
from darswin_jax.train.losses import silog_loss

BASELINES = ("cnn-unet", "swin-unet", "swin-undis-unet", "swin-upernet", "swin-undis-upernet", "dat-upernet")
SWIN_SMALL = {"embed_dim": 8, "depths": (2, 2), "num_heads": (1, 2), "uper_channels": 16}
SMALL = {name: dict(SWIN_SMALL) for name in BASELINES[1:]}
SMALL["dat-upernet"]["deformable_stages"] = (1,)
SMALL["cnn-unet"] = {"widths": (8, 16, 32)}
# Parameters of the tiny and paper configs (docs/model.md#baselines).
PARAMS = {
    "cnn-unet": (1_084_681, 31_037_633),
    "swin-unet": (770_536, 41_571_204),
    "swin-undis-unet": (770_536, 41_571_204),
    "swin-upernet": (742_752, 59_302_986),
    "swin-undis-upernet": (742_752, 59_302_986),
    "dat-upernet": (745_792, 59_336_202),
}
STEPS = 15  # by then the three are at 0.30-0.54 of their first loss (test_short_fit_lowers_the_loss asks < 0.75)


@pytest.fixture(scope="module")
def batch():
    """Four fixed fisheyes of the built-in scenes, ξ in the medium band."""
    source = data.open_source(None, count=12)
    with data.Loader(source, split="train", batch_size=4, xi_range=(0.5, 0.7), seed=3, render_size=64) as loader:
        return next(iter(loader))


# The plain Swin models are the undistorting ones without the undistortion (the same logits network, checked by
# test_plain_swin_models_are_the_undistorting_ones_on_the_raw_image), and dat-upernet's first stage is Swin-UperNet's
# (its deformable blocks start in stage 1), so these three train every parameter kind and both heads.
FITTED = ("cnn-unet", "swin-undis-unet", "dat-upernet")


@pytest.fixture(scope="module", params=FITTED)
def fitted(request, batch):
    """One baseline (two-stage tiny config): its first train-mode prediction and gradients, and the losses of STEPS
    AdamW steps on the fixed batch."""
    name = request.param
    model, _ = build_model(name, "tiny", SMALL[name], seed=0)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = optax.adamw(2e-3, weight_decay=1e-4)
    inputs = {k: jnp.asarray(batch[k]) for k in ("image", "depth", "mask", "xi")}

    @jax.jit
    def step(params, rest, opt_state, inputs):
        def loss_fn(p):
            m = nnx.merge(graphdef, p, rest, copy=True)
            pred = m(inputs["image"], inputs["xi"])
            return silog_loss(pred, inputs["depth"], inputs["mask"]), (pred, nnx.split(m, nnx.Param, ...)[2])

        (loss, (pred, rest)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), rest, opt_state, loss, pred, grads

    opt_state = tx.init(params)
    losses, first = [], None
    for _ in range(STEPS):
        params, rest, opt_state, loss, pred, grads = step(params, rest, opt_state, inputs)
        losses.append(float(loss))
        if first is None:
            first = (np.asarray(pred), grads)
    return {"name": name, "pred": first[0], "grads": first[1], "losses": losses}


@pytest.mark.slow
def test_forward_shape_and_range(fitted):
    pred = fitted["pred"]
    assert pred.shape == (4, 64, 64) and pred.dtype == np.float32
    assert np.all(np.isfinite(pred)) and pred.min() > 0 and pred.max() < 8.0


@pytest.mark.slow
def test_gradient_finite_and_nonzero_on_every_parameter(fitted):
    leaves = jax.tree_util.tree_leaves_with_path(fitted["grads"])
    assert leaves
    for path, g in leaves:
        g = np.asarray(g)
        name = jax.tree_util.keystr(path)
        assert np.all(np.isfinite(g)), name
        assert np.abs(g).max() > 0, f"{fitted['name']}: zero gradient for {name}"


@pytest.mark.slow
def test_short_fit_lowers_the_loss(fitted):
    losses = fitted["losses"]
    assert all(np.isfinite(losses))
    assert min(losses[-5:]) < 0.75 * losses[0], losses


@pytest.mark.slow
@pytest.mark.parametrize("name", BASELINES)
def test_tiny_and_paper_configs_shapes_and_parameter_counts(name):
    image = jax.ShapeDtypeStruct((2, 64, 64, 3), jnp.float32)
    xi = jax.ShapeDtypeStruct((2,), jnp.float32)
    for config, want in zip(("tiny", "paper"), PARAMS[name], strict=True):
        model = nnx.eval_shape(lambda c=config: build_model(name, c, {}, seed=0)[0])
        assert count_params(model) == want, (name, config, count_params(model))
    model.eval()
    out = nnx.eval_shape(lambda m, im, x: m(im, x), model, image, xi)
    assert out.shape == (2, 64, 64) and out.dtype == jnp.float32
    assert 0.5e6 <= PARAMS[name][0] <= 2e6  # the tiny size: DarSwin-Unet tiny's order (0.78 M)
    assert not MODELS[name].needs_table


@pytest.mark.slow
@pytest.mark.parametrize("plain, undis", [("swin-unet", "swin-undis-unet"), ("swin-upernet", "swin-undis-upernet")])
def test_plain_swin_models_are_the_undistorting_ones_on_the_raw_image(plain, undis, batch):
    a, _ = build_model(plain, "tiny", SMALL[plain], seed=0)
    b, _ = build_model(undis, "tiny", SMALL[undis], seed=0)
    assert (a.undistort, b.undistort) == (False, True)
    pa, pb = nnx.state(a, nnx.Param), nnx.state(b, nnx.Param)
    assert jax.tree.structure(pa) == jax.tree.structure(pb)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
        np.testing.assert_array_equal(x, y)  # the same parameters from the same seed
    a.eval(), b.eval()
    image = jnp.asarray(batch["image"][:2])
    out = nnx.jit(lambda m: m(image, jnp.array([0.6, 0.6])))(a)
    logits = nnx.jit(lambda m: m.logits(image))(b)
    np.testing.assert_allclose(out, a.config.max_depth * jax.nn.sigmoid(logits), rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def undis_predict():
    model, _ = build_model("swin-undis-unet", "tiny", SMALL["swin-undis-unet"], seed=0)
    model.eval()
    graphdef, state = nnx.split(model)
    return jax.jit(lambda image, xi: nnx.merge(graphdef, state)(image, xi))


@pytest.mark.slow
def test_undistorting_models_read_the_lens_per_image(undis_predict, batch):
    image = jnp.asarray(batch["image"][:2])
    a = undis_predict(image, jnp.array([0.2, 0.2]))
    b = undis_predict(image, jnp.array([0.2, 0.9]))
    np.testing.assert_allclose(a[0], b[0], atol=1e-5)  # the same image and lens: the same depth
    assert np.abs(np.asarray(a[1]) - np.asarray(b[1])).max() > 1e-3  # another lens: another undistortion
    # A lens batch of another family, and one lens without parameters for every image, under the same jit
    kb = lens.KannalaBrandt(jnp.array([0.0, 0.01]), jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    c = undis_predict(image, kb)
    d = undis_predict(image, lens.Equidistant())
    np.testing.assert_allclose(c[0], d[0], rtol=1e-5, atol=1e-5)  # KB with k = 0: the equidistant lens
    assert c.shape == d.shape == (2, 64, 64) and np.all(np.isfinite(c))


def test_configs_fail_clearly():
    assert baseline_config("swin", "tiny", depths=[2, 2], num_heads=[1, 2]).depths == (2, 2)  # JSON lists
    with pytest.raises(ValueError, match=r"unknown config 'small' for a swin baseline"):
        model_config("swin-unet", "small", {})
    with pytest.raises(ValueError, match=r"unknown SwinBaselineConfig field\(s\) \['radius_cuts'\]"):
        model_config("swin-upernet", "tiny", {"radius_cuts": 16})
    with pytest.raises(ValueError, match="unknown CnnUnetConfig field"):
        model_config("cnn-unet", "tiny", {"embed_dim": 16})
    # head_image (removed): an old run's at its default (off) loads, any other value is refused
    assert model_config("swin-unet", "tiny", {"head_image": False}) == baseline_config("swin", "tiny")
    with pytest.raises(ValueError, match=r"ModelConfig.head_image was removed"):
        model_config("swin-unet", "tiny", {"head_image": True})
    with pytest.raises(ValueError, match="divisible by num_heads"):
        model_config("swin-unet", "tiny", {"num_heads": (3, 1, 2, 4)})
    with pytest.raises(ValueError, match="must be divisible by 2"):
        model_config("cnn-unet", "tiny", {"widths": (8,) * 8})
    with pytest.raises(ValueError, match="unknown model 'resnet'"):
        build_model("resnet", "tiny", {}, seed=0)


@pytest.mark.slow
def test_a_baseline_refuses_inputs_of_the_wrong_shape():
    model, _ = build_model("cnn-unet", "tiny", SMALL["cnn-unet"], seed=0)
    with pytest.raises(ValueError, match=r"image must have shape \(B, 64, 64, 3\)"):
        model(jnp.zeros((1, 32, 32, 3)), jnp.zeros(1))
    with pytest.raises(ValueError, match=r"the lens must have shape \(2,\)"):
        model(jnp.zeros((2, 64, 64, 3)), jnp.zeros(3))


@pytest.mark.slow
def test_train_and_evaluate_a_baseline_from_the_command_line(scene_cache, tmp_path, monkeypatch, run_cli):
    import json

    from darswin_jax.models.io import load_run
    from darswin_jax.train.cli import evaluate_main, train_main

    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    monkeypatch.chdir(tmp_path)
    argv = [
        "--model", "cnn-unet", "--xi-band", "medium", "--steps", "4", "--batch-size", "4", "--panoramas", "12",
        "--render-size", "64", "--log-every", "2", "--val-images", "0", "--no-progress", "--workdir", "run",
        "--set", "widths=8,16,32",
    ]  # fmt: skip
    assert train_main(argv) == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert (run["model"], run["config"], run["overrides"]) == ("cnn-unet", "tiny", {"widths": [8, 16, 32]})
    model, config, _, step = load_run(tmp_path / "run")
    assert step == 4 and config.widths == (8, 16, 32) and type(model).__name__ == "CnnUnet"
    code, err = run_cli(evaluate_main, ["--workdir", "run", "--xi", "0.6", "--num-images", "2", "--no-floor",
                                        "--no-progress"])  # fmt: skip
    assert code == 0, err
    rows = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())["rows"]
    assert rows[0]["xi"] == 0.6 and 0 <= rows[0]["delta1"] <= 1 and rows[0]["n_images"] == 2
    # A DarSwin-Unet field for a baseline, or a config it does not have, fails before any work
    code, err = run_cli(train_main, ["--model", "swin-unet", "--xi-band", "low", "--set", "radius_cuts=8"])
    assert code == 2 and "unknown SwinBaselineConfig field" in err
    code, err = run_cli(train_main, ["--model", "cnn-unet", "--xi-band", "low", "--config", "small"])
    assert code == 2 and "unknown config 'small' for a cnn baseline" in err
