"""The three commands end to end on a tiny run: train (loss falls), interrupt + resume exactly, evaluate, predict.

Everything runs in this process so that the train and predict steps compile once (about 40 s of the budget).
"""

import contextlib
import csv
import io
import json
import os
import signal

import cv2
import numpy as np
import pytest

from darswin_jax import data
from darswin_jax.rundir import load_run_config
from darswin_jax.train.cli import evaluate_main, predict_main, train_exit_status, train_main
from darswin_jax.train.evaluate import TEST_RENDER_SIZE
from darswin_jax.train.loop import train
from darswin_jax.train.recipes import DEFAULT

STEPS = 8

COMMON = [
    "--xi-band", "medium", "--steps", str(STEPS), "--batch-size", "4", "--panoramas", "12",
    "--render-size", "64", "--log-every", "1", "--checkpoint-every", "3", "--keep", "2",
    "--val-every", "4", "--val-images", "4", "--no-progress", "--init-from", "none",
    # Two stages instead of four: the same code paths, a third less XLA compile time.
    "--set", "depths=2,2", "--set", "num_heads=1,1",
]  # fmt: skip


def losses(workdir):
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in rows if "loss" in r], rows


@pytest.fixture(scope="module")
def runs(scene_cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    mp = pytest.MonkeyPatch()
    mp.setenv("DARSWIN_CACHE", str(scene_cache(root / "cache")))
    mp.chdir(root)
    try:
        # No --workdir: the run goes to runs/<model>-<band>-<time>, and runs/latest points at it.
        assert train_main(COMMON) == 0
        runs_dir = root / "runs"
        made = [p for p in runs_dir.iterdir() if p.name.startswith("darswin-unet-medium-")]
        assert len(made) == 1 and (runs_dir / "latest").is_symlink()
        assert (runs_dir / "latest").resolve() == made[0].resolve()
        (root / "a").symlink_to(made[0])
        yield root
    finally:
        mp.undo()


def _checkpoint_steps(workdir):
    return sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())


@pytest.fixture(scope="module")
def resumed(runs):
    """Run b: run a's configuration stopped by SIGTERM after step 5, then finished by train.py --resume."""
    b = runs / "b"
    run = load_run_config(runs / "a")

    def sigterm_at_5(step, loss):
        if step == 5:
            os.kill(os.getpid(), signal.SIGTERM)  # the real handler: checkpoint, then a clean return

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        summary = train(run, b, on_step=sigterm_at_5, progress=False)
    stopped = {"summary": summary, "stdout": out.getvalue(), "checkpoints": _checkpoint_steps(b)}
    status = train_main(["--resume", "--workdir", str(b), "--no-progress"])
    return {"workdir": b, "stopped": stopped, "resume_status": status}


KB = "kb:-0.02..0.02,0.0..0.005,0.0,0.0"


@pytest.mark.slow
def test_train_writes_logs_checkpoints_and_loss_falls(runs):
    a = runs / "a"
    seq, rows = losses(a)
    assert len(seq) == STEPS and all(np.isfinite(seq))
    # Validation δ1 and abs_rel are logged at steps 4 and 8.
    vals = [r for r in rows if "val_delta1" in r]
    assert [r["step"] for r in vals] == [4, 8] and all(0 <= r["val_delta1"] <= 1 for r in vals)
    csv_lines = (a / "metrics.csv").read_text().splitlines()
    assert csv_lines[0].startswith("step,loss,lr") and len(csv_lines) == STEPS + 1
    assert sorted(int(p.name) for p in (a / "checkpoints").iterdir() if p.name.isdigit()) == [6, 8]
    run = load_run_config(a)
    assert run.xi_range == (0.5, 0.7) and run.band == "medium" and run.steps == STEPS
    assert run.config == DEFAULT.config == "default" and run.overrides == {"depths": [2, 2], "num_heads": [1, 1]}
    lr = [r["lr"] for r in rows if "lr" in r]
    # The default recipe; its warm-up is at most a tenth of the run, so none in 8 steps: the poly decay from
    # the start, steps 0 and 1 both at the base rate.
    assert (run.base_lr, run.optimizer, run.loader_options["augment"]) == (DEFAULT.lr, DEFAULT.optimizer, "flip")
    assert run.warmup_steps == 0
    base = DEFAULT.lr
    np.testing.assert_allclose(lr[:3], [base, base, base * (1 - 1 / STEPS) ** 0.9], rtol=1e-6)


@pytest.mark.slow
def test_training_reduces_the_loss_on_a_fixed_batch(runs):
    # Loss falls: the same train step, repeated on one batch, fits it step after step.
    from darswin_jax.models.io import build_model
    from darswin_jax.train.loop import Trainer

    run = load_run_config(runs / "a")
    source = data.open_source(None, count=12)
    with data.Loader(source, split="train", batch_size=4, xi_range=run.xi_range, seed=3, render_size=64) as ld:
        batch = next(iter(ld))
    model, config = build_model(run.model, run.config, run.overrides, seed=0)
    trainer = Trainer(
        model, run.model, config, max_steps=STEPS, base_lr=run.base_lr, optimizer=run.optimizer,
        warmup_steps=run.warmup_steps,
    )  # fmt: skip
    seq = [float(trainer.step(batch)) for _ in range(STEPS)]
    assert all(b < a for a, b in zip(seq, seq[1:], strict=False)), seq
    assert seq[-1] < 0.97 * seq[0], seq


@pytest.mark.slow
def test_interrupted_and_resumed_run_equals_uninterrupted(runs, resumed):
    b, stopped = resumed["workdir"], resumed["stopped"]
    summary = stopped["summary"]
    assert summary["interrupted"] and summary["step"] == 5 and summary["signal"] == signal.SIGTERM
    assert train_exit_status(summary) == 128 + signal.SIGTERM  # what train.py would exit with
    assert "stopped at step 5/8" in stopped["stdout"]
    assert f"python train.py --resume --workdir {b}" in stopped["stdout"]
    assert stopped["checkpoints"] == [3, 5]
    assert resumed["resume_status"] == 0
    seq, _ = losses(b)
    uninterrupted, _ = losses(runs / "a")
    assert len(seq) == STEPS
    assert seq == uninterrupted  # bit for bit: parameters, momentum, BatchNorm, dropout RNG, data position


@pytest.mark.slow
def test_evaluate_two_xi_and_plots(runs):
    a = runs / "a"
    # No --workdir: evaluates runs/latest (the fixture's cwd is the test root).
    assert evaluate_main(["--xi", "0.0", "0.6", "--num-images", "2", "--no-progress"]) == 0
    rows = json.loads((a / "eval" / "metrics.json").read_text())["rows"]
    assert [r["xi"] for r in rows] == [0.0, 0.6]
    for r in rows:
        assert 0 <= r["delta1"] <= r["delta2"] <= r["delta3"] <= 1 and r["abs_rel"] > 0 and r["n_images"] == 2
    csv = (a / "eval" / "metrics.csv").read_text().splitlines()
    assert csv[0].split(",")[:8] == ["xi", "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3"]
    assert len(csv) == 3
    for name in ("delta1_vs_xi.png", "abs_rel_vs_xi.png"):
        img = cv2.imread(str(a / "eval" / name))
        assert img is not None and img.shape[0] > 100
    # Independent check of one value: the checkpoint's predictions on the same test images, metrics by hand.
    from darswin_jax.models.io import load_run
    from darswin_jax.train.loop import Trainer

    model, config, run, _ = load_run(a)
    # evaluate.py renders the test sets at the benchmark's fixed size, not the run's training render size
    test = data.test_set(data.open_source(None, count=12), 0.6, render_size=TEST_RENDER_SIZE)
    pred = Trainer(model, run.model, config).predict(test["image"][:2], test["xi"][:2])
    v = test["mask"][:2] & (test["depth"][:2] > 0)
    ratio = np.maximum(pred / np.where(v, test["depth"][:2], 1), np.where(v, test["depth"][:2], 1) / pred)
    d1 = np.mean([np.mean(ratio[i][v[i]] < 1.25) for i in range(2)])
    assert rows[1]["delta1"] == pytest.approx(d1, abs=1e-6)


@pytest.mark.slow
def test_predict_on_a_photo(runs, tmp_path):
    test = data.test_set(data.open_source(None, count=12), 0.6, render_size=64)
    rgb = np.clip(data.denormalize_rgb(test["image"][0]), 0, 1)
    big = cv2.resize(rgb, (150, 150), interpolation=cv2.INTER_LINEAR)
    photo = np.zeros((150, 200, 3), np.float32)
    photo[:, 25:175] = big  # a landscape frame with the fisheye circle in the middle
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), cv2.cvtColor((photo * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    out = tmp_path / "out" / "depth"
    assert predict_main([str(path), "--xi", "0.6", "--workdir", str(runs / "a"), "--out", str(out)]) == 0
    depth = np.load(out.with_suffix(".npy"))
    assert depth.shape == (64, 64) and depth.dtype == np.float32
    u = np.linspace(-1, 1, 64)
    inside = np.hypot(u[:, None], u[None, :]) <= 1
    assert np.all(depth[~inside] == 0) and np.all((depth[inside] > 0) & (depth[inside] < 8))
    assert cv2.imread(str(out.with_suffix(".png"))) is not None
    # The photo path reproduces the direct prediction on the test image it was made from (up to resampling).
    from darswin_jax.models.io import load_run
    from darswin_jax.train.loop import Trainer

    model, config, run, _ = load_run(runs / "a")
    direct = Trainer(model, run.model, config).predict(test["image"][:1], test["xi"][:1])[0]
    assert np.median(np.abs(direct[inside] - depth[inside])) < 0.15 * np.median(direct[inside])


@pytest.mark.slow
def test_predict_with_the_cameras_tilt_levels_the_view(runs, tmp_path, run_cli):
    from darswin_jax import level
    from darswin_jax.models.io import load_run
    from darswin_jax.train.inference import Predictor
    from darswin_jax.train.predict import predict_photo, prepare_photo, read_photo

    rgb = np.random.default_rng(5).uniform(size=(120, 160, 3)).astype(np.float32)
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    kw = {"workdir": runs / "a", "announce": lambda _: None}
    plain = predict_photo(path, 0.6, out=tmp_path / "plain", **kw)
    flat = predict_photo(path, 0.6, out=tmp_path / "flat", tilt=(0.0, 0.0), **kw)
    np.testing.assert_array_equal(flat["depth"], plain["depth"])  # no tilt: no levelling
    tilted = predict_photo(path, 0.6, out=tmp_path / "tilted", tilt=(14.0, -6.0), **kw)
    # By hand: the model's view levelled, predicted level, its depth mapped back.
    model, config, run, _ = load_run(runs / "a")
    inp, mask = prepare_photo(read_photo(path), 0.6, size=config.image_size)
    view = level.level_image(inp, 0.6, 14.0, -6.0)[0]
    pred = Predictor(model, run.model, config).predict(data.normalize_rgb(view)[None], np.array([0.6], np.float32))
    back, covered = level.level_depth_back(pred[0], 0.6, 14.0, -6.0)
    np.testing.assert_allclose(tilted["depth"], np.where(mask & covered, back, 0.0), rtol=1e-6, atol=1e-6)
    assert 0.7 < tilted["mask"].sum() / mask.sum() < 0.99 and not np.any(tilted["depth"][~tilted["mask"]])
    for bad in ("100,0", "5", "a,b"):
        code, err = run_cli(predict_main, [str(path), "--xi", "0.6", "--tilt", bad, "--workdir", str(runs / "a")])
        assert code == 2 and "PITCH,ROLL in degrees within ±90" in err, err


@pytest.mark.slow
def test_evaluate_several_runs_on_one_plot(runs, resumed):
    out = runs / "compare"
    argv = ["--workdir", str(runs / "a"), "--workdir", str(resumed["workdir"]), "--label", "A", "--label", "B"]
    assert evaluate_main([*argv, "--xi", "0.6", "--num-images", "2", "--out", str(out), "--no-progress"]) == 0
    both = json.loads((out / "metrics.json").read_text())
    assert [r["label"] for r in both] == ["A", "B"] and all(len(r["rows"]) == 1 for r in both)
    # a and b are the same training run (b interrupted and resumed), so they score the same.
    assert both[0]["rows"][0]["delta1"] == both[1]["rows"][0]["delta1"]
    assert (out / "delta1_vs_xi.png").is_file() and (out / "abs_rel_vs_xi.png").is_file()
    assert (runs / "b" / "eval" / "metrics.csv").is_file()


@pytest.mark.slow
def test_train_and_evaluate_on_a_kb_family(scene_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    wd = tmp_path / "run"
    argv = [
        "--lens-family", KB, "--workdir", str(wd), "--steps", "2", "--batch-size", "4", "--panoramas", "12",
        "--render-size", "64", "--log-every", "1", "--checkpoint-every", "2", "--val-every", "2",
        "--val-images", "4", "--no-progress", "--set", "depths=2,2", "--set", "num_heads=1,1",
    ]  # fmt: skip
    assert train_main(argv) == 0
    run = load_run_config(wd)
    assert run.lens_family == KB and run.xi_range is None
    rows = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
    assert len([r for r in rows if "loss" in r]) == 2 and 0 <= rows[-1]["val_delta1"] <= 1
    out = tmp_path / "plots"
    args = ["--workdir", str(wd), "--xi", "0.6", "--lens", "kb:0.01,0,0,0", "--num-images", "2"]
    assert evaluate_main([*args, "--render-size", "64", "--no-floor", "--no-progress", "--out", str(out)]) == 0
    res = json.loads((wd / "eval" / "metrics.json").read_text())
    assert res["lens_family"] == KB and KB in res["label"] and res["xi_range"] is None
    assert (out / "lens_delta1.png").is_file() and (out / "delta1_vs_xi.png").is_file()


@pytest.mark.slow
def test_train_and_evaluate_on_a_fisheye_folder(tmp_path, monkeypatch, run_cli):
    """A native fisheye folder (KITTI-360 image_02, sparse 16-bit depth) trains a few steps end to end, each image
    through its own camera, and evaluate.py --data scores its test split per camera into metrics.csv."""
    from darswin_jax.data.fisheye_synth import write_fisheye_folder

    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "kitti"
    write_fisheye_folder("kitti360-02", folder, count=10, scale=0.1, panorama_height=64, sparse=0.3, progress=False)
    wd = tmp_path / "run"
    code, err = run_cli(train_main, ["--data", str(folder), "--xi-band", "medium", "--workdir", str(wd)])
    assert code == 2 and "--xi-band" in err and "own cameras" in err
    argv = [
        "--data", str(folder), "--workdir", str(wd), "--steps", "2", "--batch-size", "2", "--log-every", "1",
        "--checkpoint-every", "2", "--val-every", "2", "--val-images", "2", "--no-progress", "--init-from", "none",
        "--set", "depths=2,2", "--set", "num_heads=1,1",
    ]  # fmt: skip
    assert train_main(argv) == 0
    run = load_run_config(wd)
    assert run.xi_range is None and run.lens_family is None and run.data == str(folder.resolve())
    rows = [json.loads(line) for line in (wd / "metrics.jsonl").read_text().splitlines()]
    assert len([r for r in rows if "loss" in r]) == 2 and 0 <= rows[-1]["val_delta1"] <= 1
    code, err = run_cli(evaluate_main, ["--workdir", str(wd), "--data", str(folder), "--xi", "0.6"])
    assert code == 2 and "--xi" in err
    assert evaluate_main(["--workdir", str(wd), "--data", str(folder), "--no-progress"]) == 0
    with open(wd / "eval" / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["camera"] for r in table] == ["image_02"] and table[0]["lens"].startswith("unified-poly:2.2134")
    assert int(table[0]["n_images"]) == 2 and 0 <= float(table[0]["delta1"]) <= 1
    assert (wd / "eval" / "camera_metrics.png").is_file()
    code, err = run_cli(evaluate_main, ["--workdir", str(wd), "--xi", "0.6"])  # its own folder: no ξ either
    assert code == 2 and "--xi" in err
    # Without --data: the run's own folder, scored the same way.
    assert evaluate_main(["--workdir", str(wd), "--no-progress"]) == 0
    with open(wd / "eval" / "metrics.csv") as f:
        assert list(csv.DictReader(f)) == table
