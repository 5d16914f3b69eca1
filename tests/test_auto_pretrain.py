"""train.py --init-from auto (the default for darswin-unet's CPU configs): the encoder pre-training it runs first,
the cache that keeps it for later runs (reused, resumed, keyed by everything that defines it), where it does not
apply, and its errors. The training itself is a recorder here; test_pretrain.py runs the chain for real."""

import json

import pytest

from darswin_jax.train import loop
from darswin_jax.train.cli import train_main
from darswin_jax.train.pretraining import builtin_pretraining, cache_path
from darswin_jax.train.recipes import DEFAULT, PRETRAIN, QUICK


@pytest.fixture
def recorder(monkeypatch, tmp_path):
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
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    return calls, state


def _train(tmp_path, name, *argv):
    return train_main(["--xi-band", "medium", "--workdir", str(tmp_path / name), "--no-progress", *argv])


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
    built = builtin_pretraining(model=depth, xi_range=(0.5, 0.7), band="medium", config="tiny", overrides={},
                                steps=PRETRAIN.steps, seed=0)  # fmt: skip
    assert built.to_json() == by_cli.to_json() and built.model == classifier
