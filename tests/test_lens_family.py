"""train.py --lens-family: a lens family with a range per parameter (parsing, the fold check over its box, draws),
the loader drawing a lens per sample, and a short training run on a Kannala-Brandt family, evaluated."""

import json
import re

import numpy as np
import pytest

from darswin_jax import lens
from darswin_jax.data import LensFamily, Loader, ProceduralSource, render_sample
from darswin_jax.rundir import load_run_config
from darswin_jax.train import loop
from darswin_jax.train.cli import evaluate_main, train_main

KB = "kb:-0.02..0.02,0.0..0.005,0.0,0.0"


def test_lens_family_from_spec():
    fam = LensFamily.from_spec(" kb:-0.02..0.02, 0..0.005,0,0")
    assert fam == LensFamily("kb", ((-0.02, 0.02), (0.0, 0.005), (0.0, 0.0), (0.0, 0.0)))
    assert LensFamily.from_spec(fam.spec()) == fam and fam.spec() == KB
    assert len(fam.corners()) == 4 and fam.centre() == lens.KannalaBrandt(0.0, float(np.float32(0.0025)), 0.0, 0.0)
    assert LensFamily.from_spec("equisolid").draw(np.random.default_rng(0)) == lens.Equisolid()
    draws = [fam.draw(np.random.default_rng(s)) for s in range(50)]
    assert draws[3] == fam.draw(np.random.default_rng(3))  # a pure function of the generator
    k1 = np.array([d.k1 for d in draws])
    assert np.all((k1 >= -0.02) & (k1 <= 0.02)) and np.all(k1 == k1.astype(np.float32)) and k1.std() > 0.005
    assert all(d.k3 == 0.0 and d.k4 == 0.0 for d in draws)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("kb:0.1..0,0,0,0", "needs LO <= HI"),
        ("kb:0..0.1,0", "kb takes 4 comma-separated number(s), got 2"),
        ("kb:0..x,0,0,0", "parameters must be numbers"),
        ("unified:-0.1..0.5", "xi must be >= 0"),
        ("unified-poly:-0.1..2.5,0,0", "xi must be >= 0"),
        ("fisheye", "unknown lens 'fisheye'"),
    ],
)
def test_lens_family_errors(spec, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        LensFamily.from_spec(spec)


def test_lens_family_check_names_the_fold_of_a_corner():
    LensFamily.from_spec(KB).check(175.0)
    with pytest.raises(ValueError, match=r"KannalaBrandt\(k1=-0.3.* folds at theta = 60.39"):
        LensFamily.from_spec("kb:-0.3..0,0,0,0").check(175.0)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return ProceduralSource(10, height=16, cache=tmp_path_factory.mktemp("cache"), progress=False)


def test_loader_draws_a_lens_per_sample(source):
    opts = dict(size=16, render_size=32)
    loader = Loader(source, split="test", batch_size=2, lens_family=KB, epochs=1, prefetch=1, **opts)
    batch = loader.make_batch(0, 0)
    curve = batch["xi"]
    assert isinstance(curve, lens.KannalaBrandt) and lens.lens_shape(curve) == (2,)
    assert curve.k1.dtype == np.float32 and np.all(curve.k3 == 0) and curve.k1[0] != curve.k1[1]
    for j, i in enumerate(loader.epoch_order(0)[:2]):
        one = lens.KannalaBrandt(*(float(getattr(curve, k)[j]) for k in ("k1", "k2", "k3", "k4")))
        _, depth, mask = render_sample(source, int(i), one, **opts)
        np.testing.assert_array_equal(batch["depth"][j], depth)  # the batch carries exactly the lens it rendered
        np.testing.assert_array_equal(batch["mask"][j], mask)
    state = loader.get_state()
    assert state["lens_family"] == KB and state["xi_range"] is None
    other = Loader(source, split="test", batch_size=2, lens_family="kb:-0.01..0.01,0,0,0", **opts)
    with pytest.raises(ValueError, match="lens_family"):
        other.set_state(state)
    fixed = Loader(source, split="test", batch_size=2, lens_family="equisolid", **opts).make_batch(0, 0)
    assert fixed["xi"] == lens.Equisolid()
    with pytest.raises(ValueError, match="not both"):
        Loader(source, split="test", batch_size=2, lens_family=KB, xi_range=(0.5, 0.7))
    with pytest.raises(ValueError, match="folds at"):
        Loader(source, split="test", batch_size=2, lens_family="kb:-0.3..0,0,0,0")


def test_train_lens_family_bad_input(tmp_path, run_cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run_cli(train_main, ["--lens-family", "kb:-0.3..0,0,0,0"])
    assert code == 2 and "folds at theta" in err
    code, err = run_cli(train_main, ["--lens-family", "fisheye"])
    assert code == 2 and "unknown lens 'fisheye'" in err
    code, err = run_cli(train_main, ["--lens-family", KB, "--xi-band", "medium"])
    assert code == 2 and "not allowed with argument" in err
    # A unified family is the ξ path itself: the run trains on that ξ range.
    seen = []
    done = {"step": 1, "steps": 1, "interrupted": False}
    monkeypatch.setattr(loop, "train", lambda run, workdir, **kw: seen.append(run) or done)
    assert train_main(["--lens-family", "unified:0.5..0.7", "--workdir", str(tmp_path / "u")]) == 0
    assert seen[0].xi_range == (0.5, 0.7) and seen[0].lens_family is None


def test_train_and_evaluate_on_a_kb_family(tmp_path, monkeypatch):
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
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
