"""The wrong-lens experiment: a model told ξ' for images of ξ (darswin_jax.experiments.wrong_lens)."""

import json

import numpy as np
import pytest

from darswin_jax.experiments import wrong_lens
from darswin_jax.models.io import build_model, save_model


def _run(root, name, model, overrides, base):
    net, _ = build_model(model, "tiny", overrides, seed=0)
    wd = save_model(net, root / name, base=base, model_name=model)
    run = json.loads((wd / "run.json").read_text())
    run.update(model=model, xi_range=[0.5, 0.7], band="medium", data_options={"count": 10, "height": 32})
    (wd / "run.json").write_text(json.dumps(run))
    return wd


@pytest.fixture(scope="module")
def runs(scene_cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("wrong_lens")
    mp = pytest.MonkeyPatch()
    mp.setenv("DARSWIN_CACHE", str(scene_cache(root / "cache")))
    darswin = _run(
        root,
        "darswin",
        "darswin-unet",
        {"depths": (2, 2), "num_heads": (1, 1), "unproject": "cell", "head_kernel": 1},
        "tiny",
    )
    cnn = _run(root, "cnn", "cnn-unet", {}, "tiny")
    yield darswin, cnn
    mp.undo()


@pytest.mark.slow
def test_calibrated_row_is_the_evaluation_and_the_cnn_ignores_the_lens(runs):
    from darswin_jax.train.evaluate import evaluate_run

    darswin, cnn = runs
    rows = wrong_lens.run_wrong_lens(
        [str(darswin), str(cnn)], xis=(0.2, 0.6), given=(0.2, 0.6, 1.5), labels=["darswin", "cnn"], progress=False
    )
    assert len(rows) == 2 * 2 * 3
    ref = evaluate_run(str(darswin), [0.2, 0.6], floor=False, progress=False)
    for r in ref["rows"]:  # ξ' = ξ is exactly evaluate.py's score (a second implementation of the same loop)
        mine = next(x for x in rows if x["label"] == "darswin" and x["xi_true"] == r["xi"] and x["error"] == 0)
        assert mine["delta1"] == pytest.approx(r["delta1"], abs=1e-6)
        assert mine["abs_rel"] == pytest.approx(r["abs_rel"], abs=1e-6)
    for xt in (0.2, 0.6):  # the CNN never sees the lens: one score whatever ξ' it is told
        scores = {round(x["delta1"], 7) for x in rows if x["label"] == "cnn" and x["xi_true"] == xt}
        assert len(scores) == 1
    told = [x["delta1"] for x in rows if x["label"] == "darswin" and x["xi_true"] == 0.6]
    assert len(set(np.round(told, 7))) > 1  # DarSwin-Unet reads the lens it is given


def test_tolerances_from_rows():
    rows = []
    for xt in (0.2, 0.6):
        for xg, loss in ((0.2, 0.0), (0.4, 0.004), (0.6, 0.0), (0.8, 0.03), (1.0, 0.2)):
            err = round(xg - xt, 6)
            rows.append(
                {
                    "label": "m",
                    "xi_true": xt,
                    "xi_given": xg,
                    "error": err,
                    "delta1": 0.7 - (0.0 if err == 0 else loss if xt == 0.6 else 0.004 * abs(err) / 0.2),
                }
            )
    tol = wrong_lens.tolerances(rows)
    # |error| 0.2: losses 0.004 (ξ 0.2 → 0.4 and 0.6 → 0.4, 0.8) mean within 0.01 ... computed by hand below
    by_err = {}
    for r in rows:
        cal = next(x["delta1"] for x in rows if x["xi_true"] == r["xi_true"] and x["error"] == 0)
        by_err.setdefault(round(abs(r["error"]), 6), []).append(cal - r["delta1"])
    expect = {}
    for budget in (0.01, 0.05):
        ok = 0.0
        for e in sorted(by_err):
            if np.mean(by_err[e]) > budget:
                break
            ok = e
        expect[budget] = ok
    assert tol == [{"label": "m", "max_error_loss_0.01": expect[0.01], "max_error_loss_0.05": expect[0.05]}]


@pytest.mark.slow
def test_a_bad_lens_is_refused(runs):
    darswin, _ = runs
    with pytest.raises(ValueError, match="finite number"):
        wrong_lens.run_wrong_lens([str(darswin)], xis=(0.6,), given=(-0.1,), progress=False)


def test_a_missing_run_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError):
        wrong_lens.run_wrong_lens([str(tmp_path / "nothing")], xis=(0.6,), progress=False)
    assert wrong_lens.main(["--workdir", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
