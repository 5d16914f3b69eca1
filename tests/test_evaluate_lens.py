"""evaluate.py --lens: the spec parser, fixed-lens test sets scored and floored like the ξ sets, the CSV and plot,
a unified lens equal to its ξ set, and clear errors for bad lenses."""

import csv
import json
import re
import shutil

import cv2
import numpy as np
import pytest

from darswin_jax import lens, lens_text
from darswin_jax.data import ProceduralSource, fisheye_from_panorama
from darswin_jax.data import test_set as build_test_set
from darswin_jax.models.io import build_model, save_model
from darswin_jax.train.cli import evaluate_main
from darswin_jax.train.evaluate import named_lens

# TUM VI cam0 (docs/results/lens_zero_shot): a real calibration, monotone far past 175°.
TUM_VI = "kb:0.0034823894022493434,0.0007150348452162257,-0.0020532361418706202,0.00020293673591811182"


@pytest.mark.parametrize(
    "spec, want",
    [
        ("equidistant", lens.Equidistant()),
        (" Equisolid ", lens.Equisolid()),
        ("stereographic", lens.Stereographic()),
        ("unified:0.6", lens.UnifiedLens(0.6)),
        ("kb:0.1, -0.02,0.003,-4e-4", lens.KannalaBrandt(0.1, -0.02, 0.003, -4e-4)),
        ("unified-poly:2.2134,0.0168,1.6549", lens.UnifiedPolynomial(2.2134, 0.0168, 1.6549)),
        ("theta-poly:-0.094,0.142,-0.0212", lens.ThetaPolynomial(-0.094, 0.142, -0.0212)),
    ],
)
def test_lens_from_spec(spec, want):
    got = lens_text.lens_from_spec(spec)
    assert got == want
    assert lens_text.lens_from_spec(lens_text.lens_spec(got)) == got  # the text form reads back to the same lens


@pytest.mark.parametrize(
    "spec, message",
    [
        ("fisheye", "unknown lens 'fisheye'"),
        ("equidistant:1", "equidistant takes no parameters"),
        ("unified", "unified takes 1 comma-separated number(s), got 0"),
        ("unified:0.5,0.6", "got 2"),
        ("kb:0.1,0.2", "kb takes 4 comma-separated number(s), got 2"),
        ("kb:0.1,x,0,0", "parameters must be numbers"),
        ("kb:nan,0,0,0", "parameters must be finite"),
        ("unified:-0.5", "xi must be >= 0"),
        ("unified-poly:0.5,0.1", "unified-poly takes 3 comma-separated number(s), got 2"),
        ("unified-poly:-1,0,0", "xi must be >= 0"),
        ("theta-poly:0,0,0,0", "theta-poly takes 3 comma-separated number(s), got 4"),
    ],
)
def test_lens_from_spec_errors(spec, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        lens_text.lens_from_spec(spec)


def test_named_lens():
    assert named_lens("equisolid") == ("equisolid", lens.Equisolid())
    assert named_lens(f"TUM VI={TUM_VI}") == ("TUM VI", lens_text.lens_from_spec(TUM_VI))


def test_lens_test_set_contents_and_cache(tmp_path):
    source = ProceduralSource(10, height=16, cache=tmp_path, progress=False)
    opts = dict(size=16, render_size=32, cache=tmp_path)
    kb = lens_text.lens_from_spec(TUM_VI)
    ts = build_test_set(source, kb, **opts)
    assert set(ts) == {"image", "depth", "mask", "index", "lens_k1", "lens_k2", "lens_k3", "lens_k4"}
    assert np.all(ts["lens_k1"] == np.float32(kb.k1))
    i = int(source.split_indices("test")[0])
    _, depth, mask = fisheye_from_panorama(*source.load(i), kb, size=16, render_size=32)
    np.testing.assert_array_equal(ts["depth"][0], depth)
    np.testing.assert_array_equal(ts["mask"][0], mask)
    eq = build_test_set(source, lens.Equidistant(), **opts)
    assert "xi" not in eq and not any(k.startswith("lens_") for k in eq)
    # a unified lens is its ξ set: the same arrays and the same cache file
    uni = build_test_set(source, lens.UnifiedLens(0.6), **opts)
    xi = build_test_set(source, 0.6, **opts)
    for k in xi:
        np.testing.assert_array_equal(uni[k], xi[k])
    names = sorted(p.name.split("_")[0] + "_" + p.name.split("_")[1] for p in (tmp_path / "testsets").iterdir())
    assert len(names) == 3 and sum(n.startswith("lens_kb") for n in names) == 1
    with pytest.raises(ValueError, match="folds at"):
        build_test_set(source, lens.KannalaBrandt(-0.3, 0.0, 0.0, 0.0), **opts)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    root = tmp_path_factory.mktemp("lens_eval")
    mp = pytest.MonkeyPatch()
    mp.setenv("DARSWIN_CACHE", str(root / "cache"))
    model, _ = build_model(
        "darswin-unet", "tiny", {"depths": (2, 2), "num_heads": (1, 1), "unproject": "cell", "head_kernel": 1}, seed=0
    )
    wd = save_model(model, root / "run", base="tiny")
    run = json.loads((wd / "run.json").read_text())
    run.update(xi_range=[0.5, 0.7], band="medium", data_options={"count": 10, "height": 32})
    (wd / "run.json").write_text(json.dumps(run))
    yield wd
    mp.undo()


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
