"""darswin_jax.train.evaluate: test sets through other lens families (scored, floored, plotted, kept across
evaluations), named lenses, the median-scaled scores and floors in the CSV files and plots, and the learning-curve
figure that evaluate.py writes beside the metrics."""

import csv
import json
import shutil

import cv2
import numpy as np
import pytest

from darswin_jax import lens, lens_text
from darswin_jax.metrics import MEDIAN_METRIC_NAMES, METRIC_NAMES
from darswin_jax.models.io import build_model, save_model
from darswin_jax.train.cli import evaluate_main
from darswin_jax.train.evaluate import EvalResult, named_lens, plot_metrics, plot_training_curve, write_metrics

# TUM VI cam0 (docs/results/lens_zero_shot): a real calibration, monotone far past 175°.
TUM_VI = "kb:0.0034823894022493434,0.0007150348452162257,-0.0020532361418706202,0.00020293673591811182"


@pytest.fixture(scope="module")
def workdir(scene_cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("lens_eval")
    mp = pytest.MonkeyPatch()
    mp.setenv("DARSWIN_CACHE", str(scene_cache(root / "cache")))
    model, _ = build_model(
        "darswin-unet", "tiny", {"depths": (2, 2), "num_heads": (1, 1), "unproject": "cell", "head_kernel": 1}, seed=0
    )
    wd = save_model(model, root / "run", base="tiny")
    run = json.loads((wd / "run.json").read_text())
    run.update(xi_range=[0.5, 0.7], band="medium", data_options={"count": 10, "height": 32})
    (wd / "run.json").write_text(json.dumps(run))
    yield wd
    mp.undo()


def test_training_curve_is_drawn_from_the_runs_log_and_skipped_without_validation(tmp_path):
    records = [{"step": s, "loss": 0.5 - s / 1000, "images_per_s": 40.0} for s in range(10, 110, 10)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert plot_training_curve(tmp_path, tmp_path / "curve.png") is None  # no validation row yet
    records[4].update(val_delta1=0.4, val_abs_rel=0.35)
    records[-1].update(val_delta1=0.5, val_abs_rel=0.3)
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    out = plot_training_curve(tmp_path, tmp_path / "sub" / "curve.png", floor_delta1=0.44)
    assert out == tmp_path / "sub" / "curve.png"
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.shape[:2] == (440, 1210)  # 11 x 4 in at 110 dpi
    assert np.ptp(img[..., :3]) > 0.5  # something is drawn, not a blank canvas
    assert plot_training_curve(tmp_path / "missing", tmp_path / "x.png") is None


def test_named_lens():
    assert named_lens("equisolid") == ("equisolid", lens.Equisolid())
    assert named_lens(f"TUM VI={TUM_VI}") == ("TUM VI", lens_text.lens_from_spec(TUM_VI))


@pytest.mark.slow
def test_evaluate_lenses_csv_plot_and_unified_equals_xi(workdir, tmp_path):
    argv = ["--workdir", str(workdir), "--xi", "0.6", "--num-images", "2", "--render-size", "64", "--no-progress"]
    argv += ["--lens", "unified:0.6", "--lens", "equidistant", "--lens", f"TUM VI={TUM_VI}", "--out", str(tmp_path)]
    assert evaluate_main(argv) == 0
    res = json.loads((workdir / "eval" / "metrics.json").read_text())
    rows = {r["label"]: r for r in res["lenses"]}
    assert list(rows) == ["unified:0.6", "equidistant", "TUM VI"]
    assert rows["TUM VI"]["lens"] == TUM_VI
    # the unified lens through --lens is the ξ set, scored and floored exactly alike
    (xi_row,) = res["rows"]
    (xi_floor,) = res["floor"]
    for k, v in xi_row.items():
        if k != "xi":
            assert rows["unified:0.6"][k] == v, k
    for k, v in xi_floor.items():
        if k != "xi":
            assert rows["unified:0.6"][k] == v, k
    for r in rows.values():
        assert 0 <= r["delta1"] <= r["delta2"] <= 1 and r["abs_rel"] > 0 and r["n_images"] == 2
        assert 0 <= r["constant_delta1"] <= 1 and 0 <= r["per_pixel_mean_delta1"] <= 1
    assert rows["equidistant"]["delta1"] != rows["unified:0.6"]["delta1"]  # another lens, another test set
    with open(workdir / "eval" / "lens_metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["label"] for r in table] == list(rows)
    assert float(table[2]["delta1"]) == pytest.approx(rows["TUM VI"]["delta1"])
    assert {"lens", "abs_rel", "delta1", "n_images", "constant_delta1", "per_pixel_mean_abs_rel"} <= set(table[0])
    # the ξ files stay as they were: one row per ξ
    assert len((workdir / "eval" / "metrics.csv").read_text().splitlines()) == 2
    img = cv2.imread(str(tmp_path / "lens_delta1.png"))
    assert img is not None and img.shape[0] > 100


@pytest.mark.slow
def test_stereographic_scores_as_unified_xi_1(workdir, tmp_path):
    # Up to scale, which the model never sees, the stereographic lens is the unified lens at ξ = 1: its test set,
    # sampled through its own curve, must score as the ξ = 1 set does (to the float rounding of the two curves),
    # also after another parameter-free lens has been compiled and scored in the same process.
    argv = ["--workdir", str(workdir), "--xi", "1.0", "--num-images", "2", "--render-size", "64", "--no-progress"]
    argv += ["--lens", "equidistant", "--lens", "stereographic", "--no-floor", "--out", str(tmp_path)]
    assert evaluate_main(argv) == 0
    res = json.loads((workdir / "eval" / "metrics.json").read_text())
    (xi_row,) = [r for r in res["rows"] if r["xi"] == 1.0]  # the file also keeps the other tests' ξ (same options)
    rows = {r["label"]: r for r in res["lenses"]}
    for k in ("abs_rel", "rmse", "rmse_log", "silog"):
        assert rows["stereographic"][k] == pytest.approx(xi_row[k], rel=1e-3), k
    assert rows["equidistant"]["abs_rel"] != pytest.approx(xi_row["abs_rel"], rel=1e-3)


@pytest.mark.slow
def test_evaluate_lens_errors(workdir, run_cli):
    code, err = run_cli(evaluate_main, ["--workdir", str(workdir), "--lens", "kb:0.1,0.2"])
    assert code == 2 and "argument --lens" in err and "kb takes 4 comma-separated number(s), got 2" in err
    code, err = run_cli(evaluate_main, ["--workdir", str(workdir), "--lens", "fisheye"])
    assert code == 2 and "unknown lens 'fisheye'" in err
    twice = ["--lens", "equisolid", "--lens", "equisolid"]
    code, err = run_cli(evaluate_main, ["--workdir", str(workdir), *twice])
    assert code == 2 and "two test lenses share a label" in err
    code, err = run_cli(evaluate_main, ["--workdir", str(workdir), "--lens", "kb:-0.3,0,0,0"])
    assert code == 2 and "is not monotone over a 175 deg field of view" in err and "folds at theta = 60.3951 deg" in err


@pytest.mark.slow
def test_evaluating_a_few_xi_keeps_the_others_scores(workdir, tmp_path):
    # A second evaluation of other ξ must not drop the first one's scores from the run's eval/ files, as long as
    # both scored the same checkpoint the same way; scored another way (here fewer images), the file is replaced.
    wd = tmp_path / "run"
    shutil.copytree(workdir, wd, ignore=shutil.ignore_patterns("eval"))
    base = ["--workdir", str(wd), "--num-images", "2", "--render-size", "64", "--no-progress"]

    def scored() -> dict:
        return {r["xi"]: r for r in json.loads((wd / "eval" / "metrics.json").read_text())["rows"]}

    assert evaluate_main([*base, "--xi", "0.3"]) == 0
    first = scored()
    assert list(first) == [0.3]
    assert evaluate_main([*base, "--xi", "0.9", "0.0", "--no-floor"]) == 0
    both = scored()
    assert list(both) == [0.0, 0.3, 0.9] and both[0.3] == first[0.3]
    with open(wd / "eval" / "metrics.csv") as f:
        assert [float(r["xi"]) for r in csv.DictReader(f)] == [0.0, 0.3, 0.9]
    with open(wd / "eval" / "floor.csv") as f:  # the first evaluation's floor stays with its ξ
        assert [float(r["xi"]) for r in csv.DictReader(f)] == [0.3]
    # Re-scoring a ξ replaces its row: the same checkpoint and options give the same numbers.
    assert evaluate_main([*base, "--xi", "0.3", "--no-floor"]) == 0
    assert scored() == both
    assert evaluate_main([*base[:2], "--num-images", "1", *base[4:], "--xi", "0.9", "--no-floor"]) == 0
    only = scored()
    assert list(only) == [0.9] and only[0.9]["n_images"] == 1


OLD_COLUMNS = ["xi", "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "log10", "silog",
               "n_images"]  # fmt: skip
OLD_FLOOR = ["xi", "constant_delta1", "constant_abs_rel", "per_pixel_mean_delta1", "per_pixel_mean_abs_rel"]
NEW_FLOOR = ["per_image_median_delta1", "per_image_median_abs_rel", "per_pixel_mean_delta1_med",
             "per_pixel_mean_abs_rel_med"]  # fmt: skip


def _synthetic_result(workdir) -> EvalResult:
    rows, floor = [], []
    for j, xi in enumerate((0.0, 0.5, 1.0)):
        rows.append({"xi": xi, **{n: 0.1 + 0.01 * k + j / 100 for k, n in enumerate(METRIC_NAMES)}, "n_images": 3,
                     **{n: 0.2 + 0.01 * k + j / 100 for k, n in enumerate(MEDIAN_METRIC_NAMES)}})  # fmt: skip
        floor.append({"xi": xi, **{c: 0.3 + 0.01 * k for k, c in enumerate(OLD_FLOOR[1:] + NEW_FLOOR)}})
    # a row kept from an evaluation before the median-scaled scores: no *_med keys
    rows[2] = {k: v for k, v in rows[2].items() if not k.endswith("_med")}
    floor[2] = {k: floor[2][k] for k in OLD_FLOOR}
    return EvalResult(workdir=str(workdir), label="toy", step=7, xi_range=[0.4, 0.6], band="medium", rows=rows,
                      floor=floor, options={})  # fmt: skip


def test_csv_columns_old_then_median_scaled_and_plots(tmp_path):
    res = _synthetic_result(tmp_path)
    csv_path, json_path = write_metrics(res, tmp_path)
    with open(csv_path) as f:
        header = next(csv.reader(f))
    assert header == OLD_COLUMNS + [n + "_med" for n in METRIC_NAMES]  # old readers see the columns they knew
    with open(csv_path) as f:
        table = list(csv.DictReader(f))
    rows = json.loads(json_path.read_text())["rows"]
    for line, row in zip(table[:2], rows[:2], strict=True):
        for name in (*METRIC_NAMES, *MEDIAN_METRIC_NAMES):
            assert float(line[name]) == row[name], name
    assert table[2]["delta1_med"] == "" and float(table[2]["delta1"]) == rows[2]["delta1"]
    with open(tmp_path / "floor.csv") as f:
        floor = list(csv.DictReader(f))
    assert list(floor[0]) == OLD_FLOOR + NEW_FLOOR
    assert float(floor[0]["per_image_median_delta1"]) == res["floor"][0]["per_image_median_delta1"]
    assert floor[2]["per_pixel_mean_delta1_med"] == ""
    paths = plot_metrics([res, res], tmp_path / "plots")
    names = ["delta1_vs_xi.png", "abs_rel_vs_xi.png", "delta1_med_vs_xi.png", "abs_rel_med_vs_xi.png"]
    assert [p.name for p in paths] == names
    for p in paths:
        img = cv2.imread(str(p))
        assert img is not None and img.shape[:2] == (480, 768)  # 6.4 x 4 in at 120 dpi


@pytest.mark.slow
def test_evaluate_reports_median_scaled_scores_and_floors(workdir, tmp_path, capsys):
    # evaluate.py end to end: metrics.csv's median-scaled columns are metrics.json's and match the checkpoint's own
    # predictions scored by hand (np.median per image); floor.csv has the scale-aware floors; the console shows them.
    wd = tmp_path / "run"
    shutil.copytree(workdir, wd, ignore=shutil.ignore_patterns("eval"))
    argv = ["--workdir", str(wd), "--xi", "0.6", "--num-images", "3", "--render-size", "64", "--no-progress"]
    assert evaluate_main([*argv, "--lens", "equisolid", "--out", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    assert "delta1_med" in out and "image median" in out
    res = json.loads((wd / "eval" / "metrics.json").read_text())
    (row,) = res["rows"]
    with open(wd / "eval" / "metrics.csv") as f:
        (line,) = list(csv.DictReader(f))
    for name in MEDIAN_METRIC_NAMES:
        assert float(line[name]) == pytest.approx(row[name], rel=1e-12), name
    (floor,) = res["floor"]
    with open(wd / "eval" / "floor.csv") as f:
        (fline,) = list(csv.DictReader(f))
    for c in NEW_FLOOR:
        assert 0 < float(fline[c]) == pytest.approx(floor[c], rel=1e-12), c
    with open(wd / "eval" / "lens_metrics.csv") as f:
        (lline,) = list(csv.DictReader(f))
    assert 0 <= float(lline["delta1_med"]) <= 1 and float(lline["per_image_median_delta1"]) > 0
    for name in ("delta1_med_vs_xi.png", "abs_rel_med_vs_xi.png"):
        assert cv2.imread(str(tmp_path / "plots" / name)) is not None
    # by hand: the model's predictions on the same 3 test images, median-scaled with numpy
    from darswin_jax import data as data_mod
    from darswin_jax.models.io import load_run
    from darswin_jax.train.evaluate import benchmark_render_options
    from darswin_jax.train.inference import Predictor

    model, config, run, _ = load_run(wd)
    source = data_mod.open_source(run.data, progress=False, **run.data_options)
    test = data_mod.test_set(source, 0.6, **benchmark_render_options(run, 64))
    pred = np.asarray(Predictor(model, run.model, config).predict(test["image"][:3], test["xi"][:3]))
    pred = pred.reshape(test["depth"][:3].shape)  # (B, H, W) or (B, H, W, 1)
    d1, ar = [], []
    for p, t, m in zip(pred, test["depth"][:3], test["mask"][:3], strict=True):
        v = m & (t > 0)
        p, t = np.maximum(p[v].astype(np.float64), 1e-24), t[v].astype(np.float64)
        p = p * np.median(t) / np.median(p)
        d1.append(np.mean(np.maximum(p / t, t / p) < 1.25))
        ar.append(np.mean(np.abs(p - t) / t))
    assert row["delta1_med"] == pytest.approx(np.mean(d1), abs=1e-6)
    assert row["abs_rel_med"] == pytest.approx(np.mean(ar), rel=1e-4)


def test_scene_options_switch_the_style_of_built_in_runs_only(tmp_path):
    from darswin_jax.rundir import RunConfig
    from darswin_jax.train.evaluate import eval_folder, scene_options

    built_in = RunConfig(xi_range=(0.5, 0.7), data_options={"count": 300, "style": "random"})
    assert scene_options(built_in, None, None) == {"count": 300, "style": "random"}
    assert scene_options(built_in, None, "heldout") == {"count": 300, "style": "heldout"}
    with pytest.raises(ValueError, match="unknown scene style"):
        scene_options(built_in, None, "cartoon")
    with pytest.raises(ValueError, match="panorama folder"):
        scene_options(built_in, "/some/folder", "heldout")
    with pytest.raises(ValueError, match="panorama folder"):
        scene_options(RunConfig(xi_range=(0.5, 0.7), data="/some/folder"), None, "heldout")
    assert eval_folder(tmp_path) == tmp_path / "eval" and eval_folder(tmp_path, "heldout") == tmp_path / "eval-heldout"


@pytest.mark.slow
def test_evaluate_on_the_held_out_style_writes_its_own_folder(workdir):
    from darswin_jax.train.evaluate import evaluate_runs

    own = evaluate_runs([workdir], [0.6], floor=False, progress=False)["results"][0]
    held = evaluate_runs([workdir], [0.6], floor=False, progress=False, scenes="heldout")["results"][0]
    assert (workdir / "eval-heldout" / "metrics.csv").is_file()
    assert held["options"]["scenes"] == "heldout" and "scenes" not in own["options"]
    assert held["rows"][0]["delta1"] != own["rows"][0]["delta1"]  # other scenes, another score


@pytest.mark.slow
def test_evaluate_level_levels_each_image_by_its_scenes_tilt(workdir, run_cli, capsys):
    from darswin_jax import data, level
    from darswin_jax.metrics import evaluation_metrics, mean_metrics
    from darswin_jax.models.io import load_run
    from darswin_jax.train.cli import evaluate_main
    from darswin_jax.train.evaluate import benchmark_render_options, evaluate_run
    from darswin_jax.train.inference import Predictor, evaluate_test_set

    res = evaluate_run(workdir, [0.6], scenes="heldout", level=True, lenses=["kb:0.01,0,0,0"], floor=False,
                       progress=False)  # fmt: skip
    row = res["rows"][0]
    assert res["options"]["level"] is True and 0.7 < row["level_coverage"] < 1.0
    assert 0.7 < res["lenses"][0]["level_coverage"] < 1.0  # another lens family, levelled through its own curve
    # By hand: each image levelled by its scene's recorded pitch and roll, predicted, mapped back, scored where covered.
    model, config, run, _ = load_run(workdir)
    predictor = Predictor(model, run.model, config)
    source = data.open_source(None, progress=False, **{**run.data_options, "style": "heldout"})
    test = data.test_set(source, 0.6, **benchmark_render_options(run))
    n = len(test["image"])
    tilts = np.array([[source.factors(int(i))[k] for k in ("pitch_deg", "roll_deg")] for i in test["index"]])
    black = data.normalize_rgb(np.zeros(3))  # the crescent without a source: black, as outside the FOV
    views = np.stack(
        [level.level_image(im, 0.6, *t, fill=black)[0] for im, t in zip(test["image"], tilts, strict=True)]
    )
    pred = predictor.predict(views, np.full(n, 0.6, np.float32))
    back = [level.level_depth_back(p, 0.6, *t) for p, t in zip(pred, tilts, strict=True)]
    mask = test["mask"] & np.stack([b[1] for b in back])
    preds = {"image": views, "depth": test["depth"], "mask": mask, "xi": test["xi"]}
    want = mean_metrics(evaluation_metrics(np.stack([b[0] for b in back]), preds["depth"], preds["mask"]))
    assert row["delta1"] == pytest.approx(want["delta1"], abs=1e-6) and row["abs_rel"] == pytest.approx(want["abs_rel"])
    # No tilt is no levelling: the same scores to the last bit.
    plain = evaluate_test_set(predictor, test)
    zero = evaluate_test_set(predictor, test, tilts=np.zeros((n, 2)))
    assert zero.pop("level_coverage") == 1.0 and zero == plain
    # The command line: its own folder; refused where no tilt is recorded, and with the lens estimator.
    assert evaluate_main(["--workdir", str(workdir), "--scenes", "heldout", "--level", "--xi", "0.6", "--num-images",
                          "2", "--no-floor", "--no-progress"]) == 0  # fmt: skip
    assert "levelled by each scene's camera tilt" in capsys.readouterr().out
    assert (workdir / "eval-heldout-levelled" / "metrics.csv").is_file()
    code, err = run_cli(evaluate_main, ["--workdir", str(workdir), "--level", "--xi", "0.6", "--no-progress"])
    assert code == 2 and "only the built-in randomised scenes record one" in err
    with pytest.raises(ValueError, match="leave out --lens auto"):
        evaluate_run(workdir, [0.6], scenes="heldout", level=True, auto_lens=True, progress=False)
