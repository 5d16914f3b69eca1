"""Command-line parsing and bad input: every mistake gets a clear message and exit status 2, before any work."""

import json

import pytest

from darswin_jax.rundir import RunConfig
from darswin_jax.train.cli import evaluate_main, parse_overrides, predict_main, train_main

KB = "kb:-0.02..0.02,0.0..0.005,0.0,0.0"


def test_parse_overrides():
    assert parse_overrides(["embed_dim=16", "depths=2,2,4,2", "drop_path_rate=0.0", "qkv_bias=false"]) == {
        "embed_dim": 16,
        "depths": (2, 2, 4, 2),
        "drop_path_rate": 0.0,
        "qkv_bias": False,
    }
    assert parse_overrides(["num_heads=[1, 2]", "spacing=theta"]) == {"num_heads": (1, 2), "spacing": "theta"}
    for bad in ("embed_dim", "=3", "embed_dim="):
        with pytest.raises(ValueError, match="FIELD=VALUE"):
            parse_overrides([bad])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--xi-band", "extreme"], "invalid choice: 'extreme'"),
        (["--xi-range", "0.5", "1.5"], "0 <= lo <= hi <= 1"),
        (["--xi-range", "0.7", "0.5"], "0 <= lo <= hi <= 1"),
        ([], "choose the training ξ with --xi-band"),
        (["--xi-band", "low", "--xi-range", "0", "1"], "not allowed with argument"),
        (["--xi-band", "low", "--config", "huge"], "invalid choice: 'huge'"),
        (["--xi-band", "low", "--set", "embed_dim"], "FIELD=VALUE"),
        (["--xi-band", "low", "--set", "embedding=3"], "unknown ModelConfig field"),
        (["--xi-band", "low", "--set", "depths=3,2,2,2"], "even number of blocks"),
        (["--xi-band", "low", "--steps", "0"], "expected a positive int"),
        (["--xi-band", "low", "--model", "resnet"], "unknown model 'resnet'"),
        (["--xi-band", "low", "--data", "/nonexistent/panos"], "is not a folder"),
        (["--resume", "--workdir", "/nonexistent/run"], "does not exist"),
    ],
)
def test_train_bad_input(argv, message, run_cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(train_main, argv)
    assert code == 2 and message in err, err


def test_train_refuses_to_overwrite_a_run_and_resume_needs_a_checkpoint(tmp_path, run_cli):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints" / "5").mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps(RunConfig(xi_range=(0.5, 0.7)).to_json()))
    code, err = run_cli(train_main, ["--xi-band", "medium", "--workdir", str(run_dir)])
    assert code == 2 and "already holds checkpoints: pass --resume" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "run.json").write_text(json.dumps(RunConfig(xi_range=(0.5, 0.7)).to_json()))
    code, err = run_cli(train_main, ["--resume", "--workdir", str(empty)])
    assert code == 2 and "no checkpoint in" in err


def test_evaluate_bad_input(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(evaluate_main, [])
    assert code == 2 and "runs/latest does not exist (train one first" in err
    code, err = run_cli(evaluate_main, ["--workdir", str(tmp_path / "nope")])
    assert code == 2 and "does not exist" in err
    (tmp_path / "notarun").mkdir()
    code, err = run_cli(evaluate_main, ["--workdir", str(tmp_path / "notarun")])
    assert code == 2 and "is not a training run: it has no run.json" in err
    (tmp_path / "nockpt").mkdir()
    (tmp_path / "nockpt" / "run.json").write_text(json.dumps(RunConfig(xi_range=(0.5, 0.7)).to_json()))
    code, err = run_cli(evaluate_main, ["--workdir", str(tmp_path / "nockpt")])
    assert code == 2 and "has no checkpoints/ folder" in err
    code, err = run_cli(evaluate_main, ["--workdir", str(tmp_path / "nockpt"), "--xi", "0.5", "1.2"])
    assert code == 2 and "test ξ must be in [0, 1]" in err
    code, err = run_cli(evaluate_main, ["--all-xi", "--xi", "0.5"])
    assert code == 2 and "not allowed with argument" in err


def test_predict_bad_input(tmp_path, run_cli):
    code, err = run_cli(predict_main, [str(tmp_path / "missing.png"), "--xi", "0.5"])
    assert code == 2 and "missing.png does not exist" in err
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    code, err = run_cli(predict_main, [str(text), "--xi", "0.5"])
    assert code == 2 and "could not read" in err and "as an image" in err
    code, err = run_cli(predict_main, [str(text), "--xi", "-0.5"])
    assert code == 2 and "--xi must be a finite unified-model ξ >= 0" in err
    code, err = run_cli(predict_main, [str(text), "--xi", "1.5"])  # a real fisheye's ξ is taken: the file is read
    assert code == 2 and "could not read" in err
    code, err = run_cli(predict_main, [str(text), "--xi", "0", "--fov-deg", "200"])
    assert code == 2 and "beyond the unified lens' valid domain" in err
    code, err = run_cli(predict_main, [str(text)])
    assert code == 2 and "--xi" in err


def test_the_named_recipes_reach_the_run_config(captured_run, tmp_path):
    from darswin_jax.models import get_config
    from darswin_jax.train.recipes import DEFAULT, PAPER, QUICK

    # The shipped recipe: the `default` model (tiny's size, per-pixel head, polar cells, pos_conv), AdamW.
    default = captured_run(["--xi-band", "medium"])
    got = (default.config, default.overrides, default.optimizer, default.base_lr, default.steps, default.batch_size)
    assert got == ("default", {}, DEFAULT.optimizer, DEFAULT.lr, DEFAULT.steps, DEFAULT.batch_size)
    assert default.warmup_steps == min(DEFAULT.warmup_steps, DEFAULT.steps // 10)
    assert default.loader_options["augment"] == DEFAULT.augment == "flip"
    shipped = get_config("default")
    assert (shipped.embed_dim, shipped.head_kernel, shipped.unproject, shipped.pos_conv) == (16, 1, "cell", True)
    assert shipped == get_config("tiny", head_kernel=1, unproject="cell", pos_conv=True)
    # --quick: the same model and optimiser, 400 steps, from scratch
    quick = captured_run(["--xi-band", "medium", "--quick"])
    assert (quick.config, quick.steps, quick.init_from, quick.optimizer) == ("default", QUICK.steps, None, "adamw")
    # --config small: the plain small network with the default recipe; --set wins
    small = captured_run(["--xi-band", "medium", "--config", "small", "--set", "drop_path_rate=0.3"])
    assert small.config == "small" and small.optimizer == DEFAULT.optimizer
    assert small.overrides == {"drop_path_rate": 0.3}
    # The published model and recipe exactly: SGD 0.01, no warm-up, 300 steps of batch 8, published augmentation,
    # no model override, the published SILog λ
    paper = captured_run(["--xi-band", "medium", "--config", "paper"])
    got = (paper.config, paper.overrides, paper.optimizer, paper.base_lr, paper.warmup_steps, paper.steps)
    assert got == ("paper", {}, "sgd", 0.01, 0, 300) == (PAPER.config, {}, PAPER.optimizer, PAPER.lr, 0, PAPER.steps)
    assert paper.batch_size == 8 and paper.loader_options["augment"] == "published" and paper.silog_lambda == 0.85
    assert paper.weight_decay == default.weight_decay == 1e-4
    # A baseline trains its tiny config with the default recipe, from scratch
    cnn = captured_run(["--xi-band", "medium", "--model", "cnn-unet"])
    assert (cnn.config, cnn.optimizer, cnn.steps, cnn.init_from) == ("tiny", "adamw", DEFAULT.steps, None)
    mine = captured_run(
        ["--xi-range", "0", "0.1", "--optimizer", "adamw", "--lr", "1e-3", "--warmup-steps", "0", "--augment", "none",
         "--weight-decay", "0.05"]
    )  # fmt: skip
    got = (mine.optimizer, mine.base_lr, mine.warmup_steps, mine.loader_options["augment"], mine.weight_decay)
    assert got == ("adamw", 1e-3, 0, "none", 0.05)
    # A run.json written before these fields existed still loads, with the published optimiser.
    old = RunConfig(xi_range=(0.5, 0.7)).to_json()
    for key in ("optimizer", "warmup_steps", "weight_decay"):
        old.pop(key)
    back = RunConfig.from_json(old)
    assert (back.optimizer, back.warmup_steps, back.weight_decay) == ("sgd", 0, 1e-4)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--optimizer", "lion"], "invalid choice: 'lion'"),
        (["--augment", "mixup"], "invalid choice: 'mixup'"),
        (["--warmup-steps", "-1"], "expected a non-negative int"),
        (["--warmup-steps", "50", "--steps", "50"], "--warmup-steps 50 must be smaller than the 50 training steps"),
        (["--lr", "0"], "expected a positive float"),
        (["--weight-decay", "2"], "--weight-decay must lie in"),
    ],
)
def test_train_bad_optimizer_options(argv, message, run_cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(train_main, ["--xi-band", "medium", *argv])
    assert code == 2 and message in err, err


@pytest.mark.parametrize(
    "summary, status",
    [
        ({"step": 400, "steps": 400, "interrupted": False, "signal": None}, 0),
        ({"step": 57, "steps": 400, "interrupted": True, "signal": 2}, 130),  # Ctrl-C
        ({"step": 57, "steps": 400, "interrupted": True, "signal": 15}, 143),  # SIGTERM
        ({"step": 57, "steps": 400, "interrupted": True, "signal": None}, 1),
        ({"step": 57, "steps": 400, "interrupted": False, "signal": None}, 1),  # short of its steps
    ],
)
def test_train_exit_status_says_whether_the_run_finished(summary, status, monkeypatch, tmp_path):
    """train.py exits 0 only when the run reached its last step, for a new run and for --resume alike."""
    from darswin_jax.train import loop
    from darswin_jax.train.cli import train_exit_status

    assert train_exit_status(summary) == status
    monkeypatch.setattr(loop, "train", lambda run, workdir, **kw: summary)
    new = ["--xi-band", "medium", "--workdir", str(tmp_path / "new"), "--no-progress", "--init-from", "none"]
    assert train_main(new) == status
    old = tmp_path / "old"
    (old / "checkpoints" / "5").mkdir(parents=True)
    (old / "run.json").write_text(json.dumps(RunConfig(xi_range=(0.5, 0.7)).to_json()))
    assert train_main(["--resume", "--workdir", str(old), "--no-progress"]) == status


def test_train_spacing_sets_the_model_config_field(captured_run, run_cli):
    run = captured_run(["--xi-band", "medium", "--spacing", "tan", "--steps", "2"])
    assert run.overrides["spacing"] == "tan"  # recorded in run.json, so evaluate and predict build the same grid
    assert RunConfig.from_json(json.loads(json.dumps(run.to_json()))).overrides["spacing"] == "tan"
    same = captured_run(["--xi-band", "medium", "--spacing", "theta", "--set", "spacing=theta"])
    assert same.overrides["spacing"] == "theta"
    code, err = run_cli(train_main, ["--xi-band", "medium", "--spacing", "cubic"])
    assert code == 2 and "invalid choice: 'cubic'" in err
    code, err = run_cli(train_main, ["--xi-band", "medium", "--spacing", "tan", "--set", "spacing=g"])
    assert code == 2 and "--spacing tan contradicts --set spacing=g" in err
    code, err = run_cli(train_main, ["--xi-band", "medium", "--set", "spacing=cubic"])
    assert code == 2 and "ModelConfig.spacing must be one of ('g', 'theta', 'tan'), got 'cubic'" in err


def test_train_lens_family_bad_input(tmp_path, run_cli, monkeypatch, captured_run):
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(train_main, ["--lens-family", "kb:-0.3..0,0,0,0"])
    assert code == 2 and "folds at theta" in err
    code, err = run_cli(train_main, ["--lens-family", "fisheye"])
    assert code == 2 and "unknown lens 'fisheye'" in err
    code, err = run_cli(train_main, ["--lens-family", KB, "--xi-band", "medium"])
    assert code == 2 and "not allowed with argument" in err
    # A unified family is the ξ path itself: the run trains on that ξ range.
    run = captured_run(["--lens-family", "unified:0.5..0.7"])
    assert run.xi_range == (0.5, 0.7) and run.lens_family is None


def test_train_on_fisheye_folders_takes_no_xi_and_several_folders(captured_run, tmp_path, run_cli):
    """--data with native fisheye folders (repeatable): no ξ flag, data recorded as the folder or the list, no
    pre-training; a panorama folder beside them, or a ξ flag, is a one-line error."""

    def fisheye(name):
        root = tmp_path / name
        for sub in ("images", "depth", "calib"):
            (root / sub).mkdir(parents=True)
        return root

    a, b = fisheye("a"), fisheye("b")
    one = captured_run(["--data", str(a)])
    assert one.data == str(a.resolve()) and one.xi_range is None and one.lens_family is None and one.init_from is None
    two = captured_run(["--data", str(a), "--data", str(b)])
    assert two.data == [str(a.resolve()), str(b.resolve())]
    (tmp_path / "pano" / "rgb").mkdir(parents=True)
    (tmp_path / "pano" / "depth").mkdir()
    for argv, words in (
        (["--data", str(a), "--xi-band", "medium"], "--xi-band: the --data fisheye folder's images come through"),
        (["--data", str(a), "--lens-family", "equisolid"], "--lens-family: the --data fisheye folder"),
        (["--data", str(a), "--data", str(tmp_path / "pano")], "train together only as native fisheye folders"),
        (["--data", str(tmp_path / "nope")], "is not a folder"),
    ):
        code, err = run_cli(train_main, [*argv, "--workdir", str(tmp_path / "x")])
        assert code == 2 and words in err and err.count("\n") == 1, err
