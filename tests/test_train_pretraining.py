"""The encoder pre-training: pretrain.py, train.py --init-from, and the cached built-in pre-training that train.py
runs first (train.pretraining).
"""

import csv
import json

import cv2
import numpy as np
import pytest
from flax import nnx

from darswin_jax.models import DarSwinUnet, get_config
from darswin_jax.models.io import check_init_run, init_from_pretrained, load_run
from darswin_jax.rundir import load_run_config
from darswin_jax.train import loop
from darswin_jax.train.cli import pretrain_main, train_main
from darswin_jax.train.pretraining import builtin_pretraining, cache_path
from darswin_jax.train.recipes import DEFAULT, PRETRAIN, QUICK, recipe_for


@pytest.fixture
def recorder(scene_cache, monkeypatch, tmp_path):
    """Replace the training loop: record (run, workdir, resume) of each call; a pre-training call leaves a finished
    run (run.json and its last checkpoint folder) as the real loop would, unless `interrupt` says otherwise."""
    calls = []
    state = {"interrupt": None}

    def train(run, workdir, *, resume=False, **kw):
        calls.append((run, workdir, resume))
        if run.model.endswith("-classifier"):
            if state["interrupt"]:
                return {"step": 7, "steps": run.steps, "interrupted": True, "signal": state["interrupt"]}
            (workdir / "checkpoints" / str(run.steps)).mkdir(parents=True)
            (workdir / "run.json").write_text(json.dumps(run.to_json()))
        return {"step": run.steps, "steps": run.steps, "interrupted": False, "signal": None}

    monkeypatch.setattr(loop, "train", train)
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    return calls, state


def _train(tmp_path, name, *argv):
    return train_main(["--xi-band", "medium", "--workdir", str(tmp_path / name), "--no-progress", *argv])


SMALL = ["--set", "depths=2,2", "--set", "num_heads=1,1"]  # two stages: the same code paths, less compile time
# Every real depth training here: one step of batch 2 (the step's length and batch are compiled in, so one shape is
# one compiled program for the module).
DEPTH_RUN = ["--xi-band", "medium", "--steps", "1", "--batch-size", "2", "--panoramas", "6", "--render-size", "64",
             "--val-images", "0", "--no-progress", *SMALL]  # fmt: skip


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory, image_folder):
    root = tmp_path_factory.mktemp("pretrain")
    ds = image_folder(root / "ds")
    run = root / "pt"
    argv = ["--xi-band", "medium", "--data", str(ds), "--steps", "4", "--batch-size", "4", "--render-size", "64",
            "--val-every", "2", "--val-images", "2", "--log-every", "1", "--workdir", str(run), "--no-progress",
            *SMALL]  # fmt: skip
    assert pretrain_main(argv) == 0
    return root, run


def test_the_default_pre_trains_the_encoder_first_and_starts_from_it(recorder, tmp_path, capsys):
    calls, _ = recorder
    assert _train(tmp_path, "a") == 0
    (pre, pre_dir, resumed), (depth, depth_dir, _) = calls
    # The pre-training: pretrain.py's recipe for this band and seed, of the default model's encoder.
    assert (pre.model, pre.config, pre.xi_range, pre.band, pre.seed) == ("darswin-classifier", "default", (0.5, 0.7),
                                                                          "medium", 0)  # fmt: skip
    assert pre.overrides == {"num_classes": PRETRAIN.classes} and pre.steps == PRETRAIN.steps == 800
    assert (pre.batch_size, pre.data, pre.data_options["count"]) == (32, None, PRETRAIN.panoramas)
    assert not resumed and pre_dir.parent == tmp_path / "cache" / "pretrain"
    # The depth run starts from it, with the default recipe.
    assert depth.init_from == str(pre_dir) and depth_dir == tmp_path / "a"
    assert (depth.model, depth.config, depth.steps, depth.overrides) == ("darswin-unet", "default", DEFAULT.steps, {})
    assert "pre-training the encoder first (800 steps" in capsys.readouterr().out

    # A second run of the same encoder, band and seed reuses it: only the depth training runs.
    calls.clear()
    assert _train(tmp_path, "b") == 0
    ((again, _, _),) = calls
    assert again.init_from == str(pre_dir) and "(cached)" in capsys.readouterr().out


def test_the_cache_is_keyed_by_what_defines_the_pre_training(recorder, tmp_path):
    calls, _ = recorder
    variants = {
        "base": [],
        "seed": ["--seed", "1"],
        "steps": ["--pretrain-steps", "50"],
        "encoder": ["--set", "embed_dim=32", "--set", "num_heads=1,2,4,8"],
        "band": ["--xi-band", "high"],  # (the later --xi-band wins)
        "render": ["--render-size", "128"],
    }
    dirs = {}
    for name, argv in variants.items():
        calls.clear()
        assert _train(tmp_path, name, *argv) == 0
        (pre, pre_dir, _), (depth, _, _) = calls
        assert depth.init_from == str(pre_dir) and pre_dir == cache_path(pre)
        dirs[name] = pre_dir
    assert len(set(dirs.values())) == len(variants)
    calls.clear()
    assert _train(tmp_path, "head", "--set", "head_kernel=3") == 0  # a head field: the same encoder, reused
    assert len(calls) == 1 and calls[0][0].init_from == str(dirs["base"])
    pre = builtin_pretraining(xi_range=(0.5, 0.7), band="medium", config="tiny", overrides={"embed_dim": 32,
                              "num_heads": (1, 2, 4, 8), "head_kernel": 1}, steps=800, seed=0)  # fmt: skip
    assert pre.overrides == {"embed_dim": 32, "num_heads": (1, 2, 4, 8), "num_classes": 8}


def test_an_interrupted_pre_training_stops_the_run_and_resumes_next_time(recorder, tmp_path, capsys):
    calls, state = recorder
    state["interrupt"] = 2  # Ctrl-C during the pre-training: train.py exits 130 and trains no depth model
    assert _train(tmp_path, "a") == 130
    assert [c[0].model for c in calls] == ["darswin-classifier"]
    assert "run the same command again to resume it" in capsys.readouterr().out
    pre_dir = calls[0][1]
    (pre_dir / "checkpoints" / "300").mkdir(parents=True)  # what the real loop saved on the signal
    (pre_dir / "run.json").write_text(json.dumps(calls[0][0].to_json()))
    state["interrupt"] = None
    calls.clear()
    assert _train(tmp_path, "a") == 0
    (pre, again, resumed), (depth, _, _) = calls
    assert again == pre_dir and resumed and depth.init_from == str(pre_dir)


@pytest.mark.parametrize(
    "argv, reason",
    [
        (["--init-from", "none"], None),
        (["--quick"], None),
        (["--config", "paper"], None),  # the published recipe: from scratch, as its own default
        (["--config", "paper", "--init-from", "auto"], "--config paper keeps the published recipe"),
        (["--model", "cnn-unet"], None),  # a baseline's default: from scratch (auto is there on request)
        (["--model", "cnn-unet", "--config", "paper", "--init-from", "auto"], "--config paper keeps the published"),
        (["--data", "DATA"], "--data: the built-in pre-training is measured on the built-in scenes only"),
    ],
)
def test_where_it_does_not_apply_the_run_starts_from_scratch(argv, reason, recorder, tmp_path, capsys):
    calls, _ = recorder
    (tmp_path / "DATA").mkdir()
    argv = [str(tmp_path / "DATA") if a == "DATA" else a for a in argv]
    assert _train(tmp_path, "a", *argv) == 0
    ((run, _, _),) = calls
    assert run.model != "darswin-classifier" and run.init_from is None
    out = capsys.readouterr().out
    assert (reason is None and "pre-train" not in out) or (reason is not None and reason in out)
    if "--quick" in argv:
        assert run.steps == QUICK.steps


def test_a_lens_family_run_has_no_auto_pre_training(recorder, tmp_path, capsys):
    calls, _ = recorder
    assert train_main(["--lens-family", "kb:-0.02..0.02,0,0,0", "--workdir", str(tmp_path / "a"), "--no-progress"]) == 0
    assert len(calls) == 1 and calls[0][0].init_from is None and "a lens-family run" in capsys.readouterr().out


def test_auto_pre_training_errors_come_before_any_work(recorder, tmp_path, run_cli):
    calls, _ = recorder
    code, err = run_cli(train_main, ["--xi-band", "medium", "--init-from", "none", "--pretrain-steps", "10"])
    assert code == 2 and "--pretrain-steps sets the length of --init-from auto" in err
    code, err = run_cli(train_main, ["--xi-band", "medium", "--model", "cnn-unet", "--pretrain-steps", "10"])
    assert code == 2 and "--pretrain-steps sets the length of --init-from auto, not of --init-from none" in err
    argv = ["--xi-band", "medium", "--model", "cnn-unet", "--config", "paper", "--init-from", "auto",
            "--pretrain-steps", "10"]  # fmt: skip
    code, err = run_cli(train_main, argv)
    assert code == 2 and "no --init-from auto pre-training here: --config paper keeps the published recipe" in err
    code, err = run_cli(train_main, ["--xi-band", "medium", "--pretrain-steps", "0"])
    assert code == 2 and "expected a positive int" in err
    (tmp_path / "old" / "checkpoints" / "5").mkdir(parents=True)
    code, err = run_cli(train_main, ["--xi-band", "medium", "--workdir", str(tmp_path / "old")])
    assert code == 2 and "already holds checkpoints: pass --resume" in err
    assert calls == []  # nothing trained, the pre-training included


def test_a_baseline_pre_trains_its_own_encoder_when_asked(recorder, tmp_path):
    """--init-from auto for a baseline: its classifier with the same recipe, its encoder fields only, in a cache
    folder named by the classifier; swin-unet and swin-upernet share one encoder, the undistorting models another."""
    calls, _ = recorder
    dirs = {}
    for model in ("cnn-unet", "swin-unet", "swin-upernet", "swin-undis-unet", "dat-upernet"):
        calls.clear()
        argv = ["--model", model, "--init-from", "auto", "--set", "uper_channels=16"] if "upernet" in model else [
            "--model", model, "--init-from", "auto"]  # fmt: skip
        assert _train(tmp_path, model, *argv) == 0
        if model == "swin-upernet":  # swin-unet's pre-training, reused: a decoder field is not the encoder's
            ((depth, _, _),) = calls
            assert depth.init_from == str(dirs["swin-unet"])
            continue
        (pre, pre_dir, _), (depth, _, _) = calls
        assert depth.init_from == str(pre_dir) and depth.model == model and depth.steps == DEFAULT.steps
        assert (pre.steps, pre.batch_size, pre.data_options["count"]) == (800, 32, PRETRAIN.panoramas)
        assert pre.overrides == {"num_classes": PRETRAIN.classes}
        assert pre_dir.name.startswith(f"{pre.model}-tiny-medium-800steps-seed0-")
        dirs[model] = pre_dir
    assert [load.parent.name for load in dirs.values()] == ["pretrain"] * 4
    models = {m: json.loads((d / "run.json").read_text())["model"] for m, d in dirs.items()}
    assert models == {"cnn-unet": "cnn-classifier", "swin-unet": "swin-classifier",
                      "swin-undis-unet": "swin-undis-classifier", "dat-upernet": "dat-classifier"}  # fmt: skip


@pytest.mark.parametrize("depth", ["darswin-unet", "swin-unet", "swin-undis-upernet", "dat-upernet", "cnn-unet"])
def test_builtin_pretraining_is_pretrain_py_with_its_defaults(recorder, tmp_path, depth):
    """The cache's run is the one `pretrain.py --model CLASSIFIER --xi-band medium` trains: the two build their
    RunConfig apart, and a field that drifted would silently train (and cache) another recipe."""
    from darswin_jax.models.io import MODELS
    from darswin_jax.train.cli import pretrain_main

    calls, _ = recorder
    classifier = MODELS[depth].pretraining
    assert pretrain_main(["--model", classifier, "--xi-band", "medium", "--workdir", str(tmp_path / "p"),
                          "--no-progress"]) == 0  # fmt: skip
    ((by_cli, _, _),) = calls
    config = recipe_for(depth).config  # train.py's: DarSwin-Unet's default, a baseline's tiny
    built = builtin_pretraining(model=depth, xi_range=(0.5, 0.7), band="medium", config=config, overrides={},
                                steps=PRETRAIN.steps, seed=0)  # fmt: skip
    assert built.to_json() == by_cli.to_json() and built.model == classifier


@pytest.mark.slow
def test_pretrain_writes_a_classifier_run_with_top1(pretrained):
    import json

    _, run = pretrained
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    tops = [r["val_top1"] for r in rows if "val_top1" in r]
    assert len(tops) == 2 and all(t in (0.0, 0.5, 1.0) for t in tops)  # 2 held-out images
    model, config, cfg_run, step = load_run(run)
    assert cfg_run.model == "darswin-classifier" and config.num_classes == 2 and step == 4
    with open(run / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [float(r["val_top1"]) for r in table if r["val_top1"]] == tops


@pytest.mark.slow
def test_a_stopped_pretraining_names_pretrain_py_to_resume_it(pretrained, tmp_path, capsys):
    import os
    import signal

    from darswin_jax.rundir import load_run_config
    from darswin_jax.train.loop import train

    _, run = pretrained
    workdir = tmp_path / "stopped"

    def sigterm_at_2(step, loss):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # the real handler: checkpoint, then a clean return

    summary = train(load_run_config(run), workdir, on_step=sigterm_at_2, progress=False)
    assert summary["interrupted"] and summary["step"] == 2
    advice = f"python pretrain.py --resume --workdir {workdir}"
    assert advice in capsys.readouterr().out
    assert pretrain_main(advice.split()[2:] + ["--no-progress"]) == 0  # the advice, as given, finishes it
    assert load_run(workdir)[3] == 4


@pytest.mark.slow
def test_init_from_loads_the_pretrained_encoder_and_mirrors_it_into_the_decoder(pretrained):
    _, run = pretrained
    classifier, config, _, _ = load_run(run)
    unet_config = get_config("default", depths=(2, 2), num_heads=(1, 1))  # pretrain.py's default model
    unet = DarSwinUnet(unet_config, rngs=nnx.Rngs(5))
    fresh_head = nnx.state(unet.head, nnx.Param)
    fresh_head = {str(k): np.asarray(v) for k, v in nnx.to_flat_state(fresh_head)}
    message = init_from_pretrained(unet, "darswin-unet", run)
    assert "mirrored" in message

    def flat(module):
        return {str(k): np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}

    want, got = flat(classifier.encoder), flat(unet.encoder)
    assert want.keys() == got.keys() and all(np.array_equal(want[k], got[k]) for k in want)
    norm_want, norm_got = flat(classifier.norm), flat(unet.norm)
    assert norm_want.keys() == norm_got.keys() and all(np.array_equal(norm_want[k], norm_got[k]) for k in norm_want)
    # The one decoder stage (2 stages) works at encoder stage 0's geometry and holds its weights.
    enc0, dec = flat(classifier.encoder.stages[0]), flat(unet.decoder_stages[0])
    assert enc0.keys() == dec.keys() and all(np.array_equal(enc0[k], dec[k]) for k in enc0)
    head = flat(unet.head)
    assert all(np.array_equal(head[k], fresh_head[k]) for k in head)  # the head keeps its own initialisation

    other = DarSwinUnet(get_config("default", depths=(2, 2), num_heads=(1, 1), embed_dim=8), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="embed_dim: 16 there, 8 here"):
        init_from_pretrained(other, "darswin-unet", run)


@pytest.mark.slow
def test_train_init_from_cli(scene_cache, pretrained, run_cli, monkeypatch):
    root, run = pretrained
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(root / "cache")))
    # pretrain.py and train.py default to the same model, so its encoder loads as it is
    base = DEPTH_RUN
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d1"), "--init-from", str(root / "nowhere")])
    assert code == 2 and "does not exist" in err
    code, err = run_cli(
        train_main, [*base, "--workdir", str(root / "d2"), "--init-from", str(run), "--set", "embed_dim=8"]
    )
    assert code == 2 and "embed_dim" in err
    code, _ = run_cli(train_main, [*base, "--workdir", str(root / "d3"), "--init-from", str(run)])
    assert code == 0
    # A depth run starts another run of its model (fine-tuning), on other scenes here, and no other model.
    code, _ = run_cli(train_main, [*base, "--workdir", str(root / "d4"), "--init-from", str(root / "d3"),
                                   "--scene-seed", "1"])  # fmt: skip
    assert code == 0
    assert load_run_config(root / "d4").data_options == {"count": 6, "seed": 1, "style": "classic"}
    # seed 0 is written as before the option; the style always (a run.json without one is classic)
    assert load_run_config(root / "d3").data_options == {"count": 6, "style": "classic"}
    with pytest.raises(ValueError, match="that depth run trained 'darswin-unet'"):
        check_init_run("cnn-unet", root / "d3")
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d6"), "--init-from", str(root / "d3"),
                                     "--set", "head_kernel=3"])  # fmt: skip
    assert code == 2 and "model config differs" in err and "head_kernel: 1 there, 3 here" in err
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d7"), "--data", str(root / "ds"),
                                     "--scene-seed", "1"])  # fmt: skip
    assert code == 2 and "do not apply with --data" in err


@pytest.mark.slow
def test_init_from_a_depth_run_loads_every_weight(tmp_path):
    from darswin_jax.models.io import build_model

    assert train_main([*DEPTH_RUN, "--init-from", "none", "--workdir", str(tmp_path / "a")]) == 0
    trained = load_run(tmp_path / "a")[0]
    run = load_run_config(tmp_path / "a")
    fresh, _ = build_model("darswin-unet", run.config, run.overrides, seed=7)
    weights = nnx.Any(nnx.Param, nnx.BatchStat)

    def flat(module):
        return {str(k): np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(module, weights))}

    before = flat(fresh)
    message = init_from_pretrained(fresh, "darswin-unet", tmp_path / "a")
    want, got = flat(trained), flat(fresh)
    assert "the whole model" in message and f"{sum(v.size for v in want.values()):,} values" in message
    assert want.keys() == got.keys() and all(np.array_equal(want[k], got[k]) for k in want)
    assert any(not np.array_equal(before[k], got[k]) for k in got)  # it did change the fresh model


@pytest.mark.slow
def test_evaluate_and_predict_refuse_a_pretraining_run(pretrained, run_cli, tmp_path):
    from darswin_jax.train.cli import evaluate_main, predict_main

    _, run = pretrained
    code, err = run_cli(evaluate_main, ["--workdir", str(run), "--xi", "0.6", "--no-progress"])
    assert code == 2 and "pre-training (classification) run" in err
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.zeros((32, 32, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo), "--xi", "0.6", "--workdir", str(run)])
    assert code == 2 and "pre-training (classification) run" in err


@pytest.mark.slow
def test_train_default_runs_the_cached_pre_training_first(scene_cache, tmp_path, monkeypatch, capsys):
    """The real chain: `train.py --xi-band medium` pre-trains (into the cache), then trains depth from it; a second
    run reuses the cached pre-training as it is."""
    import dataclasses

    from darswin_jax.rundir import load_run_config
    from darswin_jax.train import pretraining

    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    # The `pretrained` fixture's sizes (2 classes, batch 4, 2 held-out images, 4 steps) and the depth runs' of the
    # other tests here: the same compiled programs, so the chain costs little compilation of its own.
    small = dataclasses.replace(pretraining.PRETRAIN, panoramas=8, val_images=2, batch_size=4, classes=2)
    monkeypatch.setattr(pretraining, "PRETRAIN", small)
    base = [*DEPTH_RUN, "--pretrain-steps", "4"]
    assert train_main([*base, "--workdir", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    (pre_dir,) = [p for p in (tmp_path / "cache" / "pretrain").iterdir() if p.is_dir()]
    classifier_run = load_run_config(pre_dir)
    assert classifier_run.model == "darswin-classifier" and classifier_run.steps == 4
    assert classifier_run.loader_options["render_size"] == 64 and classifier_run.overrides["depths"] == [2, 2]
    assert classifier_run.overrides["num_classes"] == 2 and classifier_run.data_options["num_classes"] == 2
    assert sorted(p.name for p in (pre_dir / "checkpoints").iterdir()) == ["4"]
    assert load_run_config(tmp_path / "a").init_from == str(pre_dir)
    assert f"initialised from pre-training run {pre_dir} (step 4)" in out
    stamp = (pre_dir / "checkpoints" / "4").stat().st_mtime_ns
    assert train_main([*base, "--workdir", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "(cached)" in out and "pre-training the encoder first" not in out
    assert (pre_dir / "checkpoints" / "4").stat().st_mtime_ns == stamp
    assert load_run_config(tmp_path / "b").init_from == str(pre_dir)


def test_a_classic_pre_training_cached_before_the_scene_styles_is_reused(recorder, tmp_path, capsys):
    calls, _ = recorder
    pre = builtin_pretraining(xi_range=(0.5, 0.7), band="medium", config="default", overrides={}, steps=800, seed=0)
    legacy = cache_path(pre, legacy=True)
    assert legacy != cache_path(pre) and pre.data_options["style"] == "classic"
    old = pre.to_json()
    old["data_options"] = {k: v for k, v in old["data_options"].items() if k != "style"}  # as it was written then
    (legacy / "checkpoints" / "800").mkdir(parents=True)
    (legacy / "run.json").write_text(json.dumps(old))
    assert _train(tmp_path, "a") == 0
    ((depth, _, _),) = calls  # no pre-training: the old folder is the encoder
    assert depth.init_from == str(legacy) and "(cached)" in capsys.readouterr().out
    calls.clear()
    assert _train(tmp_path, "b", "--scenes", "random") == 0  # another style has no such folder: it pre-trains
    assert [c[0].model for c in calls] == ["darswin-classifier", "darswin-unet"]
    assert calls[0][1] != legacy
