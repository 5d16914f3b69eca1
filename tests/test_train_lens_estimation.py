"""The lens estimator in the commands: train.py --task lens (it learns; resume), predict.py and evaluate.py with
--lens auto (the same as passing the estimated lens by hand), and bad input."""

import json

import cv2
import numpy as np
import pytest

from darswin_jax import data, lens
from darswin_jax.models.io import build_model, save_model
from darswin_jax.rundir import RunConfig
from darswin_jax.train.cli import evaluate_main, predict_main, train_main
from darswin_jax.train.lens_estimation import (
    estimate_lens,
    load_estimator,
    predict_lens,
    resolve_lens_run,
)
from darswin_jax.train.loop import train
from darswin_jax.train.recipes import ESTIMATOR_LENSES

# Two far-apart clusters of lenses: a short run must tell them apart (the mean ξ is 1.4 away from both).
TWO_CLUSTERS = "mix:1*unified:0.0..0.3|1*unified:2.5..3.0"
SCENES = {"count": 30, "height": 32}  # 6 test panoramas


def _estimator_run(workdir, steps, lenses=TWO_CLUSTERS):
    run = RunConfig(
        xi_range=None, lens_family=lenses, model="lens-estimator", config="tiny", steps=steps, batch_size=16,
        base_lr=1e-2, optimizer="adamw", warmup_steps=5, checkpoint_every=steps, val_every=steps, val_images=8,
        data_options=SCENES, loader_options={"size": 48, "render_size": 96, "fov_deg": 175.0, "augment": "flip"},
    )  # fmt: skip
    return train(run, workdir, progress=False)


@pytest.fixture(scope="module")
def runs(scene_cache, tmp_path_factory):
    """(a trained tiny lens estimator, an untrained tiny depth model), on 30 small built-in scenes."""
    root = tmp_path_factory.mktemp("lens_estimation")
    mp = pytest.MonkeyPatch()
    mp.setenv("DARSWIN_CACHE", str(scene_cache(root / "cache")))
    summary = _estimator_run(root / "lens", 80)  # at 0.23 of the mean-ξ error by then (the test asks < 0.5)
    model, _ = build_model(
        "darswin-unet", "tiny", {"depths": (2, 2), "num_heads": (1, 1), "unproject": "cell", "head_kernel": 1}, seed=0
    )
    depth = save_model(model, root / "depth", base="tiny")
    run = json.loads((depth / "run.json").read_text())
    run.update(xi_range=[0.5, 0.7], band="medium", data_options=SCENES)
    (depth / "run.json").write_text(json.dumps(run))
    yield root / "lens", depth, summary
    mp.undo()


@pytest.mark.slow
def test_the_estimator_learns(runs):
    lens_run, _, summary = runs
    rows = [json.loads(line) for line in (lens_run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["val_xi_mae"] == pytest.approx(summary["val"]["xi_mae"]) and "val_radius_px" in rows[-1]
    # Held-out images (the test split through eight epochs of lens draws): the estimator against their mean ξ.
    source = data.open_source(None, progress=False, **SCENES)
    n = len(source.split_indices("test"))
    loader = data.Loader(source, split="test", batch_size=n, lens_family=TWO_CLUSTERS, seed=7, epochs=8, prefetch=1,
                         size=48, render_size=96, augment="none")  # fmt: skip
    batches = list(loader)
    truth = np.concatenate([b["xi"] for b in batches]).astype(np.float64)
    guess = np.concatenate([predict_lens(load_estimator(lens_run)[0], b["image"]) for b in batches])
    mean_error = np.abs(truth - truth.mean()).mean()
    assert len(truth) == 8 * n and mean_error > 0.5
    assert np.abs(guess - truth).mean() < 0.5 * mean_error


def _photo(tmp_path, xi, index=0):
    """A built-in scene through unified ξ as a 200 x 240 photo (its 175° circle inscribed in the centred square)."""
    source = data.open_source(None, progress=False, **SCENES)
    rgb, _ = source.load(index)
    fish = data.fisheye_from_panorama(rgb, np.zeros(rgb.shape[:2], np.float32) + 1.0, xi, size=200,
                                      render_size=200)[0]  # fmt: skip
    photo = np.zeros((200, 240, 3), np.float32)
    photo[:, 20:220] = fish
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), (np.clip(photo, 0, 1)[..., ::-1] * 255).astype(np.uint8))
    return path


@pytest.mark.slow
def test_predict_lens_auto_is_the_estimated_lens_given_by_hand(runs, tmp_path, capsys):
    lens_run, depth_run, _ = runs
    photo = _photo(tmp_path, 0.2)
    out = tmp_path / "auto"
    code = predict_main([str(photo), "--lens", "auto", "--lens-model", str(lens_run), "--workdir", str(depth_run),
                         "--out", str(out)])  # fmt: skip
    assert code == 0
    said = capsys.readouterr().out
    saved = json.loads((tmp_path / "auto_lens.json").read_text())
    assert saved["family"] == "unified" and saved["estimator"] == str(lens_run) and saved["fov_deg"] == 175.0
    assert f"estimated lens: unified ξ = {saved['xi']:.3f}" in said
    # The estimate is the estimator's on the prepared photo.
    from darswin_jax.train.predict import prepare_photo, read_photo

    view = prepare_photo(read_photo(photo), 0.0, size=48)[0]
    assert saved["xi"] == pytest.approx(estimate_lens(view, load_estimator(lens_run))["xi"], abs=1e-6)
    # Without --xi or --calib the lens is estimated too; then the same ξ given by hand gives the same depth.
    assert predict_main([str(photo), "--lens-model", str(lens_run), "--workdir", str(depth_run), "--out",
                         str(tmp_path / "default")]) == 0  # fmt: skip
    by_hand = tmp_path / "hand"
    assert predict_main([str(photo), "--xi", repr(saved["xi"]), "--workdir", str(depth_run), "--out",
                         str(by_hand)]) == 0  # fmt: skip
    auto = np.load(out.with_suffix(".npy"))
    np.testing.assert_array_equal(np.load(tmp_path / "default.npy"), auto)
    np.testing.assert_array_equal(np.load(by_hand.with_suffix(".npy")), auto)
    assert not (tmp_path / "hand_lens.json").exists()


@pytest.mark.slow
def test_evaluate_lens_auto_scores_each_image_with_its_estimate(runs, tmp_path, monkeypatch):
    from darswin_jax.lens_fit import equivalent_xi
    from darswin_jax.models.io import load_run
    from darswin_jax.train.evaluate import benchmark_render_options, evaluate_run
    from darswin_jax.train.inference import Predictor, data_mesh, evaluate_test_set

    lens_run, depth_run, _ = runs
    res = evaluate_run(depth_run, [0.2], lenses=["equisolid"], auto_lens=True, lens_model=lens_run, num_images=4,
                       floor=False, progress=False)  # fmt: skip
    rows = {r["set"]: r for r in res["lens_auto"]}
    assert set(rows) == {"xi=0.2", "equisolid"}
    assert rows["xi=0.2"]["delta1"] == res["rows"][0]["delta1"]  # the calibrated score beside it
    assert rows["equisolid"]["xi_true"] == pytest.approx(float(equivalent_xi(lens.Equisolid())))
    # By hand: the estimator on each test image, then the depth model told that ξ.
    model, config, run, _ = load_run(depth_run)
    predictor = Predictor(model, run.model, config, mesh=data_mesh())
    estimator = load_estimator(lens_run)
    source = data.open_source(None, progress=False, **SCENES)
    render = benchmark_render_options(run)
    for label, curve in (("xi=0.2", 0.2), ("equisolid", lens.Equisolid())):
        test = data.test_set(source, curve, **render)
        seen = data.test_set(source, curve, **{**render, "size": 48})
        xi_hat = predict_lens(estimator[0], seen["image"][:4])
        by_hand = evaluate_test_set(predictor, {"image": test["image"][:4], "depth": test["depth"][:4],
                                                "mask": test["mask"][:4], "xi": xi_hat.astype(np.float32)})  # fmt: skip
        assert rows[label]["delta1_auto"] == by_hand["delta1"] and rows[label]["abs_rel_auto"] == by_hand["abs_rel"]
        assert rows[label]["xi_est_mean"] == pytest.approx(xi_hat.mean())
    # The command line: lens_auto.csv beside the usual files. Without another --lens the sets are the ξ sets and
    # auto_test_lenses' (here cut to two of them, each lens family being a compile of its own).
    from darswin_jax.train import lens_estimation

    names = [name for name, _ in lens_estimation.auto_test_lenses()]
    assert {"unified:3", "equidistant", "equisolid", "kitti360-02", "woodscape-fv"} <= set(names)
    shortlist = [x for x in lens_estimation.auto_test_lenses() if x[0] in ("equidistant", "kitti360-02")]
    monkeypatch.setattr(lens_estimation, "auto_test_lenses", lambda: shortlist)
    monkeypatch.chdir(tmp_path)
    argv = ["--workdir", str(depth_run), "--xi", "0.2", "--lens", "auto", "--lens-model", str(lens_run),
            "--num-images", "4", "--no-floor", "--no-progress", "--out", str(tmp_path / "plots")]  # fmt: skip
    code = evaluate_main(argv)
    assert code == 0
    assert (depth_run / "eval" / "lens_auto.csv").is_file() and (tmp_path / "plots" / "lens_auto.png").is_file()
    with open(depth_run / "eval" / "lens_auto.csv") as f:
        sets = [line.split(",")[0] for line in f.read().splitlines()[1:]]
    assert sets == ["xi=0.2", "equidistant", "kitti360-02"]


@pytest.mark.slow
def test_train_task_lens_command_and_resume(scene_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    monkeypatch.chdir(tmp_path)
    wd = tmp_path / "runs" / "lens"
    # classic scenes: the 12 the other tests render (the recipe's own randomised ones: the next test)
    args = ["--task", "lens", "--config", "tiny", "--steps", "3", "--batch-size", "4", "--panoramas", "12",
            "--scenes", "classic", "--workdir", str(wd), "--no-progress", "--val-images", "4",
            "--checkpoint-every", "2"]  # fmt: skip
    assert train_main(args) == 0
    run = json.loads((wd / "run.json").read_text())
    assert run["model"] == "lens-estimator" and run["lens_family"] == ESTIMATOR_LENSES and run["xi_range"] is None
    assert run["loader_options"]["size"] == 48 and run["loader_options"]["render_size"] == 512
    assert run["data_options"] == {"count": 12, "style": "classic"}
    assert (wd / "metrics.csv").read_text().splitlines()[0].endswith("val_xi_mae,val_radius_px")
    assert resolve_lens_run(wd) == wd
    latest = tmp_path / "runs" / "latest-lens"  # a finished run under runs/ is the default estimator
    assert latest.resolve() == wd.resolve() and not (tmp_path / "runs" / "latest").exists()
    latest.unlink()
    assert train_main(["--resume", "--workdir", str(wd), "--extend-to", "4", "--no-progress"]) == 0
    assert json.loads((wd / "run.json").read_text())["steps"] == 4
    assert latest.resolve() == wd.resolve()  # so is a resumed one


def test_the_recipe_trains_on_the_randomised_scenes_unless_told(captured_run):
    # not the depth runs' classic default: trained on those, the estimator learned their style
    runs = [captured_run(["--task", "lens", *argv, "--no-progress"]) for argv in ([], ["--scenes", "classic"])]
    assert [r.data_options for r in runs] == [{"count": 300, "style": "random"}, {"count": 300, "style": "classic"}]


def test_bad_input(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.zeros((40, 40, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo)])
    assert code == 2 and "no lens estimator" in err and "--xi or --calib" in err
    code, err = run_cli(predict_main, [str(photo), "--lens", "auto", "--fov-deg", "120"])
    assert code == 2 and "--fov-deg 120 does not apply" in err
    code, err = run_cli(predict_main, [str(photo), "--xi", "0.5", "--lens-model", "x"])
    assert code == 2 and "--lens-model is the lens estimator of --lens auto" in err
    code, err = run_cli(predict_main, [str(photo), "--lens", "auto", "--xi", "0.5"])
    assert code == 2 and "not allowed with argument" in err
    code, err = run_cli(predict_main, [str(photo), "--lens-model", str(tmp_path)])
    assert code == 2 and "no run.json there" in err
    depth = tmp_path / "depth"
    depth.mkdir()
    (depth / "run.json").write_text(json.dumps(RunConfig(xi_range=(0.5, 0.7)).to_json()))
    code, err = run_cli(predict_main, [str(photo), "--lens-model", str(depth)])
    assert code == 2 and "is a darswin-unet run, not a lens estimator" in err
    code, err = run_cli(evaluate_main, ["--workdir", str(depth), "--lens-model", str(depth)])
    assert code == 2 and "add --lens auto" in err
    code, err = run_cli(train_main, ["--task", "lens", "--xi-band", "medium"])
    assert code == 2 and "--xi-band is a depth-training flag" in err
    code, err = run_cli(train_main, ["--task", "lens", "--model", "cnn-unet"])
    assert code == 2 and "--model cnn-unet is a depth model" in err
    code, err = run_cli(train_main, ["--task", "lens", "--lens-family", "mix:1*kb:-0.3..0,0,0,0"])
    assert code == 2 and "folds at" in err
    code, err = run_cli(train_main, ["--task", "lens", "--set", "hidden=0"])
    assert code == 2 and "positive" in err
