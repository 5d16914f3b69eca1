"""darswin_jax.train.evaluate: test sets through other lens families (scored, floored, plotted, kept across
evaluations), named lenses, and the learning-curve figure that evaluate.py writes beside the metrics."""

import csv
import json
import shutil

import cv2
import numpy as np
import pytest

from darswin_jax import lens, lens_text
from darswin_jax.models.io import build_model, save_model
from darswin_jax.train.cli import evaluate_main
from darswin_jax.train.evaluate import named_lens, plot_training_curve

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
