"""models.io and the baselines' encoder pre-training: their classifiers (shape, gradient, the undistorting one
against the plain one on the cubemap), loading a classifier's encoder into each depth baseline (what is copied, what
is left, the errors), and the real pretrain.py → train.py --init-from chain for one baseline."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from darswin_jax import cubemap, lens
from darswin_jax.checkpoint import Checkpointer
from darswin_jax.models.io import CLASSIFIERS, MODELS, build_model, init_from_pretrained
from darswin_jax.rundir import RunConfig, checkpoint_dir

# Two stages (DAT: its second deformable) and three CNN levels: every code path, little compile time.
SWIN = {"depths": [2, 2], "num_heads": [1, 1], "deformable_stages": [1]}
CNN = {"widths": [8, 16, 32]}
SMALL = {"swin-classifier": SWIN, "swin-undis-classifier": SWIN, "dat-classifier": SWIN, "cnn-classifier": CNN}


@pytest.fixture(scope="module")
def batch():
    image = jax.random.normal(jax.random.key(0), (2, 64, 64, 3))
    return image, jnp.array([0.55, 0.65]), jnp.array([1, 4])


def test_every_depth_model_names_a_classifier_of_its_own_encoder_kind():
    depth = [n for n, e in MODELS.items() if e.task == "depth"]
    assert sorted(CLASSIFIERS) == sorted({MODELS[n].pretraining for n in depth})
    for name in depth:
        assert MODELS[MODELS[name].pretraining].encoder == MODELS[name].encoder
    assert MODELS["swin-unet"].pretraining == MODELS["swin-upernet"].pretraining == "swin-classifier"
    assert MODELS["swin-undis-unet"].pretraining == "swin-undis-classifier"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SMALL))
def test_classifier_logits_and_gradients(name, batch):
    image, xi, labels = batch
    model, config = build_model(name, "tiny", {**SMALL[name], "num_classes": 5}, seed=0)
    model.eval()  # (BatchNorm's running statistics, not mutated under the gradient's trace)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    @jax.jit  # one compiled program: op-by-op dispatch of the deformable model costs minutes
    def loss_and_grads(p):
        def loss(p):
            out = nnx.merge(graphdef, p, rest)(image, xi)
            return -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(out), labels[:, None], axis=1)), out

        return jax.grad(loss, has_aux=True)(p)

    grads, logits = loss_and_grads(params)
    assert logits.shape == (2, 5) and bool(jnp.isfinite(logits).all())
    leaves = jax.tree_util.tree_flatten_with_path(grads)[0]
    assert all(bool(jnp.isfinite(g).all()) for _, g in leaves)
    # Every parameter moves the loss: the encoder's first layer and the head alike.
    dead = [jax.tree_util.keystr(p) for p, g in leaves if not bool(jnp.any(g != 0))]
    assert dead == []
    with pytest.raises(ValueError, match="image must have shape"):
        model(image[:, :32], xi)


@pytest.mark.slow
def test_the_undistorting_classifier_is_the_plain_one_on_the_cubemap(batch):
    image, xi, _ = batch
    undis, config = build_model("swin-undis-classifier", "tiny", SWIN, seed=3)
    plain, _ = build_model("swin-classifier", "tiny", SWIN, seed=3)  # the same weights: the same construction
    canvas = jnp.stack([cubemap.to_cubemap(im, lens.UnifiedLens(x), size=64, fov_deg=config.fov_deg)
                        for im, x in zip(image, xi, strict=True)])  # fmt: skip
    forward = nnx.jit(lambda m, x, lens_xi: m(x, lens_xi))  # one program each, not op-by-op dispatch
    np.testing.assert_allclose(forward(undis, image, xi), forward(plain, canvas, xi), rtol=1e-5, atol=1e-5)


def _classifier_run(tmp_path, name, overrides, *, seed=7):
    """A pre-training run folder holding `name`'s classifier, its batch statistics moved off their initial values."""
    model, _ = build_model(name, "tiny", overrides, seed=seed)
    model.train()
    # updates BatchNorm's statistics (compiled: op-by-op dispatch of a whole model is slower than its compilation)
    nnx.jit(lambda m, x: m(x, jnp.full((4,), 0.6)))(model, jax.random.normal(jax.random.key(seed), (4, 64, 64, 3)))
    workdir = tmp_path / name
    workdir.mkdir()
    run = RunConfig(xi_range=(0.5, 0.7), band="medium", model=name, config="tiny", overrides=overrides, steps=5)
    (workdir / "run.json").write_text(json.dumps(run.to_json()))
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(workdir)) as ck:
        ck.save(5, {"model": {"params": params, "rest": rest}}, {"step": 5})
    return workdir, model


def _flat(module, *kinds):
    return {str(k): np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(module, nnx.Any(*(kinds or (nnx.Param,)))))}


def _same(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.slow
@pytest.mark.parametrize(
    "depth, classifier",
    [("swin-unet", "swin-classifier"), ("swin-undis-upernet", "swin-classifier"), ("dat-upernet", "dat-classifier"),
     ("cnn-unet", "cnn-classifier")],
)  # fmt: skip
def test_init_from_copies_the_encoder_and_leaves_the_decoder(depth, classifier, tmp_path):
    overrides = SMALL[classifier]
    workdir, source = _classifier_run(tmp_path, classifier, {**overrides, "num_classes": 3})
    model, _ = build_model(depth, "tiny", {**overrides, "head_kernel": 1} if overrides is SWIN else overrides, seed=0)
    before = _flat(model)
    message = init_from_pretrained(model, depth, workdir)
    assert f"initialised from pre-training run {workdir} (step 5)" in message
    enc, src = (model.down, source.down) if depth == "cnn-unet" else (model.encoder, source.encoder)
    assert _same(_flat(enc, nnx.Param, nnx.BatchStat), _flat(src, nnx.Param, nnx.BatchStat))
    if depth == "cnn-unet":  # the batch statistics came too (they differ from a fresh model's)
        fresh = build_model(depth, "tiny", overrides, seed=0)[0]
        assert not _same(_flat(model.down, nnx.BatchStat), _flat(fresh.down, nnx.BatchStat))
    after = _flat(model)
    changed = {k for k in after if not np.array_equal(after[k], before[k])}
    if depth == "swin-unet":  # the bottleneck norm, and the one decoder stage mirrored from encoder stage 0
        assert _same(_flat(model.norm), _flat(source.norm)) and "mirrored" in message
        assert _same(_flat(model.decoder_stages[0]), _flat(source.encoder.stages[0]))
        assert all(k.startswith(("('encoder'", "('norm'", "('decoder_stages'")) for k in changed)
    else:
        root = "('down'" if depth == "cnn-unet" else "('encoder'"
        assert changed and all(k.startswith(root) for k in changed) and "mirrored" not in message
    assert not any("head" in k for k in changed)


@pytest.mark.slow
def test_init_from_refuses_another_encoder_kind_or_config(tmp_path):
    swin, _ = _classifier_run(tmp_path, "swin-classifier", SWIN)
    cnn, _ = _classifier_run(tmp_path, "cnn-classifier", CNN)

    def load(name, overrides, run):
        return init_from_pretrained(build_model(name, "tiny", overrides, seed=0)[0], name, run)

    with pytest.raises(ValueError, match="cnn encoder .* swin-unet has a swin encoder .*--model swin-classifier"):
        load("swin-unet", SWIN, cnn)
    with pytest.raises(ValueError, match="pre-trained a swin encoder .* dat-upernet has a dat encoder"):
        load("dat-upernet", SWIN, swin)
    with pytest.raises(ValueError, match="embed_dim: 16 there, 8 here"):
        load("swin-upernet", {**SWIN, "embed_dim": 8}, swin)
    with pytest.raises(ValueError, match="widths"):
        load("cnn-unet", {"widths": [8, 16, 64]}, cnn)
    # A decoder field is not the encoder's: UPerNet's channels may differ.
    load("swin-upernet", {**SWIN, "uper_channels": 8}, swin)


@pytest.mark.slow
def test_pretrain_a_baseline_then_train_it_from_its_encoder(scene_cache, tmp_path, monkeypatch, run_cli, capsys):
    """The real chain for cnn-unet: pretrain.py --model cnn-classifier, train.py --init-from RUN; and a classifier
    of another kind is refused before any training."""
    from darswin_jax.rundir import load_run_config
    from darswin_jax.train.cli import pretrain_main, train_main

    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    sets = ["--set", "widths=8,16,32"]
    pre = tmp_path / "pre"
    argv = ["--model", "cnn-classifier", "--xi-band", "medium", "--panoramas", "12", "--steps", "2", "--batch-size",
            "4", "--render-size", "64", "--val-images", "4", "--val-every", "2", "--workdir", str(pre), "--no-progress",
            *sets]  # fmt: skip
    assert pretrain_main(argv) == 0
    assert load_run_config(pre).model == "cnn-classifier"
    rows = [json.loads(line) for line in (pre / "metrics.jsonl").read_text().splitlines()]
    assert [r["val_top1"] for r in rows if "val_top1" in r][0] in (0.0, 0.25, 0.5, 0.75, 1.0)
    base = ["--model", "cnn-unet", "--xi-band", "medium", "--steps", "1", "--batch-size", "2", "--panoramas", "6",
            "--render-size", "64", "--val-images", "0", "--no-progress", *sets]  # fmt: skip
    capsys.readouterr()
    assert train_main([*base, "--workdir", str(tmp_path / "d"), "--init-from", str(pre)]) == 0
    assert f"initialised from pre-training run {pre} (step 2)" in capsys.readouterr().out
    assert load_run_config(tmp_path / "d").init_from == str(pre)
    code, err = run_cli(train_main, ["--model", "swin-unet", "--xi-band", "medium", "--init-from", str(pre)])
    assert code == 2 and "it pre-trained a cnn encoder (cnn-classifier), but swin-unet has a swin encoder" in err
    assert "pretrain.py --model swin-classifier" in err
    code, err = run_cli(pretrain_main, ["--model", "cnn-classifier", "--xi-band", "medium", "--config", "small"])
    assert code == 2 and "unknown config 'small' for a cnn baseline" in err
