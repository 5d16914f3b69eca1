"""The zero-shot experiment driver: the summary's arithmetic, the figure from CSVs, and a minimal end-to-end run
that trains, reuses, resumes and refuses mixed settings."""

import contextlib
import csv
import json
import math

import pytest

from darswin_jax._lock import file_lock
from darswin_jax.experiments import write_csv, zero_shot


def _rows():
    # medium band [0.5, 0.7]: in band ξ = 0.5, 0.6; out of band 0, 1.0 and 1.2 (outside [0, 1]: not in "worst").
    values = {0.0: 0.40, 0.5: 0.70, 0.6: 0.66, 1.0: 0.50, 1.2: 0.30}
    return [{"model": "m", "band": "medium", "xi": x, "delta1": d, "abs_rel": 1 - d} for x, d in values.items()]


def test_summary_in_band_worst_and_out_of_band():
    (s,) = zero_shot.summarize(_rows())
    assert s["in_band_delta1"] == pytest.approx(0.68)
    assert s["worst_delta1"] == pytest.approx(0.40) and s["worst_xi"] == 0.0
    assert s["out_of_band_delta1"] == pytest.approx((0.40 + 0.50 + 0.30) / 3, abs=1e-4)
    assert s["in_band_abs_rel"] == pytest.approx(0.32) and s["test_xis"] == 5
    assert s["worst_minus_in_band"] == pytest.approx(0.40 - 0.68)


def test_readable_table_orders_by_band_and_bolds_the_best_of_each_band():
    # A second model on medium, worse in band and in AbsRel but better at ξ = 0, in the worst case and flatter.
    values = {0.0: 0.50, 0.5: 0.60, 0.6: 0.56, 1.0: 0.45, 1.2: 0.20}
    other = [{"model": "n", "band": "medium", "xi": x, "delta1": d, "abs_rel": 1 - d} for x, d in values.items()]
    high = [{**r, "band": "high"} for r in _rows()]  # alone in its band: nothing to beat
    rows = high + _rows() + other
    lines = zero_shot.readable_table(rows, zero_shot.summarize(rows)).splitlines()
    assert lines[0] == (
        "| model | band | in-band δ1 | AbsRel | δ1 at ξ = 0 | δ1 at ξ = 0.3 | δ1 at ξ = 0.6 | "
        "δ1 at ξ = 1 | worst δ1 over [0, 1] | worst − in band |"
    ).replace(" δ1 at ξ = 0.3 |", "")
    # ξ = 0.3 was not evaluated: no column. Medium first (bands in XI_BANDS order), models in their order.
    assert lines[2] == "| m | medium | **0.680** | **0.320** | 0.400 | **0.660** | **0.500** | 0.400 | −0.280 |"
    assert lines[3] == "| n | medium | 0.580 | 0.420 | **0.500** | 0.560 | 0.450 | **0.450** | **−0.130** |"
    assert lines[4] == "| m | high | 0.500 | 0.500 | 0.400 | 0.660 | 0.500 | 0.400 | −0.100 |"


def test_plot_regenerates_the_figures_from_the_csvs(tmp_path):
    write_csv(tmp_path / "zero_shot.csv", _rows())
    write_csv(tmp_path / "floor.csv", [{"xi": x, "per_pixel_mean_delta1": 0.44, "per_pixel_mean_abs_rel": 0.45}
                                       for x in (0.0, 0.5, 1.0)])  # fmt: skip
    assert zero_shot.main(["--plot-only", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "delta1.png").stat().st_size > 1000 and (tmp_path / "abs_rel.png").stat().st_size > 1000
    assert "| m | medium | 0.680 | 0.320 |" in (tmp_path / "table.md").read_text()


def test_collect_only_tabulates_the_evaluated_pairs_and_trains_nothing(tmp_path, monkeypatch, capsys):
    import darswin_jax.train.cli as cli

    def refuse(*_a, **_k):
        raise AssertionError("--collect-only must not train or evaluate")

    monkeypatch.setattr(cli, "train_main", refuse)
    monkeypatch.setattr(cli, "evaluate_main", refuse)
    root, out = tmp_path / "runs", tmp_path / "out"
    argv = ["--collect-only", "--models", "darswin-unet", "--bands", "medium", "high", "--xi", "0.5", "0.6",
            "--root", str(root), "--out", str(out)]  # fmt: skip
    assert zero_shot.main(argv) == 2  # nothing evaluated yet: an error, not an empty table
    assert "no evaluated (model, band) pair" in capsys.readouterr().err
    ev = root / "darswin-unet-medium" / "eval"  # one pair evaluated, the other (high) still training
    ev.mkdir(parents=True)
    write_csv(
        ev / "metrics.csv", [{"xi": x, "delta1": d, "abs_rel": 1 - d} for x, d in ((0.5, 0.7), (0.6, 0.66), (0.9, 0.5))]
    )
    write_csv(ev / "floor.csv", [{"xi": x, "per_pixel_mean_delta1": 0.44, "per_pixel_mean_abs_rel": 0.45}
                                 for x in (0.5, 0.6)])  # fmt: skip
    (root / "darswin-unet-high").mkdir()
    assert zero_shot.main(argv) == 0
    rows = list(csv.DictReader((out / "zero_shot.csv").open()))
    assert [(r["model"], r["band"], float(r["xi"])) for r in rows] == [
        ("darswin-unet", "medium", 0.5),
        ("darswin-unet", "medium", 0.6),
    ]
    (s,) = list(csv.DictReader((out / "summary.csv").open()))
    assert float(s["in_band_delta1"]) == pytest.approx(0.68) and (out / "delta1.png").is_file()


def test_training_curves_of_the_evaluated_pairs_only(tmp_path):
    root = tmp_path / "runs"
    log = [
        {"step": 10, "loss": 0.5, "val_delta1": ""},
        {"step": 20, "loss": 0.4, "val_delta1": 0.55},
        {"step": 20, "loss": 0.38, "val_delta1": 0.57},
    ]  # step 20 logged again after a resume: the last counts
    for pair, evaluated in (("darswin-unet-medium", True), ("cnn-unet-medium", False)):
        write_csv(root / pair / "metrics.csv", log)
        if evaluated:
            write_csv(root / pair / "eval" / "metrics.csv", [{"xi": 0.6, "delta1": 0.6, "abs_rel": 0.3}])
    out = tmp_path / "out"
    argv = ["--collect-only", "--models", "darswin-unet", "cnn-unet", "--bands", "medium", "--xi", "0.6",
            "--root", str(root), "--out", str(out)]  # fmt: skip
    assert zero_shot.main(argv) == 0
    curves = [{**r, "step": int(r["step"]), "loss": float(r["loss"]),
               "val_delta1": float(r["val_delta1"]) if r["val_delta1"] else ""}
              for r in csv.DictReader((out / "training.csv").open())]  # fmt: skip
    assert curves == [
        {"model": "darswin-unet", "band": "medium", "step": 10, "loss": 0.5, "val_delta1": ""},
        {"model": "darswin-unet", "band": "medium", "step": 20, "loss": 0.38, "val_delta1": 0.57},
    ]  # cnn-unet still trains: not drawn until it is evaluated, as in the δ1 figure
    assert (out / "training.png").stat().st_size > 1000
    (out / "training.png").unlink()
    assert zero_shot.main(["--plot-only", "--out", str(out)]) == 0  # redrawn from the CSVs
    assert (out / "training.png").stat().st_size > 1000


def test_preset_cpu_is_the_default_recipe_for_every_model():
    from darswin_jax.train.recipes import DEFAULT

    args = zero_shot.preset_args("cpu")  # no --config: each model's own CPU config (DarSwin-Unet's default)
    assert args[args.index("--steps") + 1] == str(DEFAULT.steps) and "--config" not in args
    assert args[args.index("--init-from") + 1] == "none"
    pre = zero_shot.preset_args("cpu-pretrained")  # the same recipe after every encoder's pre-training
    assert pre[: pre.index("--init-from")] == args[: args.index("--init-from")]
    assert pre[pre.index("--init-from") + 1] == "auto"
    with pytest.raises(ValueError, match="unknown preset"):
        zero_shot.preset_args("gpu")


@pytest.mark.slow
def test_driver_end_to_end_trains_reuses_resumes(scene_cache, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    train = ("--steps 2 --warmup-steps 0 --batch-size 2 --panoramas 8 --render-size 64 --val-images 0 "
             "--checkpoint-every 1 --set depths=2,2 --set num_heads=1,1")  # fmt: skip
    argv = ["--models", "darswin-unet", "--bands", "medium", "--xi", "0.6", "1.0", "--root", str(tmp_path / "runs"),
            "--out", str(tmp_path / "out"), "--train-args", train, "--eval-args", "--num-images 2 --render-size 64",
            "--no-progress"]  # fmt: skip
    assert zero_shot.main(argv) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "zero_shot.csv").open()))
    assert [(r["model"], r["band"], float(r["xi"])) for r in rows] == [("darswin-unet", "medium", 0.6),
                                                                       ("darswin-unet", "medium", 1.0)]  # fmt: skip
    for name in ("summary.csv", "summary.md", "zero_shot.md", "floor.csv", "delta1.png", "abs_rel.png", "training.png"):
        assert (tmp_path / "out" / name).is_file(), name
    run = tmp_path / "runs" / "darswin-unet-medium"
    logged = [int(r["step"]) for r in csv.DictReader((run / "metrics.csv").open())]
    curves = list(csv.DictReader((tmp_path / "out" / "training.csv").open()))
    assert logged and [int(r["step"]) for r in curves] == logged  # the run's own log, pair by pair

    # A finished pair is reused: neither command runs again.
    def refuse(*_a, **_k):
        raise AssertionError("should have been reused")

    monkeypatch.setattr("darswin_jax.train.cli.train_main", refuse)
    monkeypatch.setattr("darswin_jax.train.cli.evaluate_main", refuse)
    assert zero_shot.main(argv) == 0
    assert "reused" in capsys.readouterr().out
    monkeypatch.undo()
    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))

    # An interrupted pair (checkpoints short of its steps) resumes with train.py --resume.
    cfg = json.loads((run / "run.json").read_text())
    cfg["steps"] = 3
    (run / "run.json").write_text(json.dumps(cfg))
    calls = []
    monkeypatch.setattr("darswin_jax.train.cli.train_main", lambda a: calls.append(a) or 0)
    assert zero_shot.main(argv) == 0
    assert calls == [["--resume", "--workdir", str(run), "--no-progress"]]

    # Other arguments for the same folder are refused.
    bad = [*argv[:-5], "--train-args", train + " --seed 3", *argv[-3:]]
    assert zero_shot.main(bad) == 2
    assert "other arguments" in capsys.readouterr().err


def test_drivers_side_by_side_share_the_grid(tmp_path, monkeypatch, capsys):
    """A pair another driver holds is skipped, then waited for after the others: each pair runs once per driver."""
    root = tmp_path / "runs"
    other = contextlib.ExitStack()
    other.enter_context(file_lock(root / "a-medium.lock"))  # another driver is training a / medium
    calls = []

    def run_pair(model, band, *_a, **_k):
        calls.append((model, band))
        if (model, band) == ("b", "high"):
            other.close()  # ... and finishes while this one trains its last free pair
        return root / f"{model}-{band}"

    monkeypatch.setattr(zero_shot, "run_pair", run_pair)
    done = zero_shot.run_grid(["a", "b"], ["medium", "high"], root, [], [0.6])
    assert calls == [("b", "medium"), ("a", "high"), ("b", "high"), ("a", "medium")]
    assert done == [root / f"{m}-{b}" for m, b in calls]
    assert "a / medium: another driver holds it" in capsys.readouterr().out


def test_a_model_keeps_its_colour_whichever_models_are_drawn():
    everything = zero_shot.model_colours(["darswin-unet", "swin-unet", "swin-undis-unet", "cnn-unet", "dat-upernet"])
    alone = zero_shot.model_colours(["cnn-unet", "darswin-unet"])
    assert alone == {"cnn-unet": everything["cnn-unet"], "darswin-unet": everything["darswin-unet"]}
    assert len(set(everything.values())) == 5  # distinct colours
    # An unregistered name takes a colour no registered model uses.
    other = zero_shot.model_colours(["mine", "cnn-unet"])
    assert other["mine"] not in everything.values() and other["cnn-unet"] == everything["cnn-unet"]
    # The fixed order names exactly the registry's depth models (kept literal: --plot-only does not import JAX).
    from darswin_jax.models.io import MODELS

    assert sorted(zero_shot._COLOUR_ORDER) == sorted(n for n, e in MODELS.items() if e.task == "depth")


def test_the_readable_table_rounds_once():
    # 0.65453 rounds to 0.655; rounded to 4 digits first (0.6545) it would print 0.654 beside its own ξ = 1 cell.
    rows = [{**r, "delta1": 0.65453 if r["xi"] == 1.0 else max(r["delta1"], 0.7)} for r in _rows()]
    line = zero_shot.readable_table(rows, zero_shot.summarize(rows)).splitlines()[2]
    cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
    assert cells[-3] == cells[-2] == "0.655"  # δ1 at ξ = 1 and the worst δ1 (at ξ = 1)


def test_pairs_from_an_earlier_output_folder_fill_in_what_root_lacks(tmp_path, capsys):
    earlier, root, out = tmp_path / "earlier", tmp_path / "runs", tmp_path / "out"
    old = [
        {"model": m, "band": "medium", "xi": x, "delta1": d, "abs_rel": 1 - d}
        for m, d in (("darswin-unet", 0.6), ("cnn-unet", 0.75), ("swin-unet", 0.5))
        for x in (0.5, 0.6, 0.9)
    ]
    write_csv(earlier / "zero_shot.csv", old)
    write_csv(
        earlier / "training.csv",
        [
            {"model": m, "band": "medium", "step": 10, "loss": 0.3, "val_delta1": ""}
            for m in ("darswin-unet", "cnn-unet")
        ],
    )
    write_csv(earlier / "floor.csv", [{"xi": 0.6, "per_pixel_mean_delta1": 0.44, "per_pixel_mean_abs_rel": 0.45}])
    write_csv(
        root / "darswin-unet-medium" / "eval" / "metrics.csv",
        [{"xi": x, "delta1": 0.7, "abs_rel": 0.2} for x in (0.5, 0.6, 0.9)],
    )
    write_csv(root / "darswin-unet-medium" / "metrics.csv", [{"step": 10, "loss": 0.2, "val_delta1": 0.7}])
    argv = ["--collect-only", "--models", "cnn-unet", "darswin-unet", "--bands", "medium", "--xi", "0.5", "0.6",
            "--root", str(root), "--out", str(out), "--pairs-from", str(earlier)]  # fmt: skip
    assert zero_shot.main(argv) == 0
    rows = [(r["model"], float(r["xi"]), float(r["delta1"])) for r in csv.DictReader((out / "zero_shot.csv").open())]
    # --root's darswin-unet replaces the earlier one; cnn-unet comes from the earlier folder; swin-unet is not asked
    # for, and ξ = 0.9 is not in --xi. In --models order.
    assert rows == [("cnn-unet", 0.5, 0.75), ("cnn-unet", 0.6, 0.75), ("darswin-unet", 0.5, 0.7),
                    ("darswin-unet", 0.6, 0.7)]  # fmt: skip
    curves = [(r["model"], float(r["loss"])) for r in csv.DictReader((out / "training.csv").open())]
    assert curves == [("cnn-unet", 0.3), ("darswin-unet", 0.2)]
    assert (out / "floor.csv").is_file() and (out / "delta1.png").is_file()
    assert zero_shot.main([*argv[:-1], str(tmp_path / "nowhere")]) == 2
    assert "no zero_shot.csv there" in capsys.readouterr().err


def _seed_rows(model, band, in_band, worst, worst_xi=0.0):
    # The test ξ 0, 0.3 and 1 at worst + 0.05 but the worst at worst_xi; two in-band ξ at in_band ± 0.01.
    lo, hi = {"medium": (0.5, 0.7), "high": (0.85, 1.0)}[band]
    values = {0.0: worst + 0.05, 0.3: worst + 0.05, 1.0: worst + 0.05, lo: in_band - 0.01, hi: in_band + 0.01}
    values[worst_xi] = worst
    return [{"model": model, "band": band, "xi": x, "delta1": d, "abs_rel": 1 - d} for x, d in values.items()]


def test_over_seeds_averages_each_seeds_statistics_and_judges_the_goal_on_the_means(tmp_path):
    # Seed 0 holds three models on medium and one pair on high; seed 1 holds the medium darswin/cnn pair; a third
    # folder the subject alone (a seed whose baseline run lives elsewhere, or is missing).
    seed0 = (_seed_rows("darswin-unet", "medium", 0.73, 0.70) + _seed_rows("cnn-unet", "medium", 0.76, 0.64)
             + _seed_rows("swin-unet", "medium", 0.70, 0.665) + _seed_rows("darswin-unet", "high", 0.70, 0.69)
             + _seed_rows("cnn-unet", "high", 0.72, 0.58))  # fmt: skip
    seed1 = _seed_rows("darswin-unet", "medium", 0.69, 0.66) + _seed_rows("cnn-unet", "medium", 0.74, 0.60)
    seed2 = _seed_rows("darswin-unet", "medium", 0.71, 0.68, worst_xi=1.0)
    folders = []
    for i, rows in enumerate((seed0, seed1, seed2)):
        write_csv(tmp_path / f"s{i}" / "zero_shot.csv", rows)
        folders.append(tmp_path / f"s{i}")
    xi_rows, summary, goal = zero_shot.over_seeds(folders)
    s = {(r["model"], r["band"]): r for r in summary}
    d = s[("darswin-unet", "medium")]
    assert d["seeds"] == 3
    assert d["in_band_delta1_mean"] == pytest.approx(0.71) and d["in_band_delta1_min"] == pytest.approx(0.69)
    assert d["in_band_delta1_max"] == pytest.approx(0.73)
    assert d["worst_delta1_mean"] == pytest.approx((0.70 + 0.66 + 0.68) / 3)  # each seed's own worst
    assert s[("cnn-unet", "medium")]["seeds"] == 2 and s[("swin-unet", "medium")]["seeds"] == 1
    at = {(r["model"], r["band"], r["xi"]): r for r in xi_rows}
    zero = at[("darswin-unet", "medium", 0.0)]  # seeds 0 and 1 have their worst there, seed 2 at ξ = 1
    assert zero["seeds"] == 3 and zero["delta1_mean"] == pytest.approx((0.70 + 0.66 + 0.73) / 3)
    assert zero["delta1_min"] == pytest.approx(0.66) and zero["delta1_max"] == pytest.approx(0.73)
    g = {r["band"]: r for r in goal}
    # medium: the CNN is the best baseline in band (0.75 over 2 seeds, the Swin-Unet 0.70) and the toughest in the
    # worst case is the Swin-Unet (0.665, one seed; the CNN 0.62): gap 0.71 − 0.75, lead 0.68 − 0.665; per-seed
    # gaps only where both ran.
    m = g["medium"]
    assert m["best_baseline"] == "cnn-unet" and m["in_band_gap"] == pytest.approx(-0.04)
    assert m["paired_in_band_gaps"] == pytest.approx([-0.03, -0.05])
    assert m["in_band_within_margin"] == "no"
    assert m["toughest_baseline"] == "swin-unet" and m["worst_lead"] == pytest.approx(0.015)
    assert m["worst_above_every_baseline"] == "yes"
    h = g["high"]
    assert h["in_band_gap"] == pytest.approx(-0.02) and h["in_band_within_margin"] == "yes"
    assert h["worst_lead"] == pytest.approx(0.11) and h["subject_seeds"] == 1
    # Only the models asked for: without the Swin-Unet the CNN is the toughest in the worst case too.
    _, _, goal = zero_shot.over_seeds(folders, models=["darswin-unet", "cnn-unet"], bands=["medium"])
    assert [(r["band"], r["toughest_baseline"]) for r in goal] == [("medium", "cnn-unet")]
    assert goal[0]["worst_lead"] == pytest.approx(0.68 - 0.62)


def test_over_seeds_command_writes_its_tables_and_figure_and_refuses_bad_folders(tmp_path, capsys):
    for i, (a, b) in enumerate(((0.73, 0.76), (0.69, 0.74))):
        write_csv(
            tmp_path / f"s{i}" / "zero_shot.csv",
            _seed_rows("darswin-unet", "medium", a, 0.65) + _seed_rows("cnn-unet", "medium", b, 0.6),
        )
    write_csv(tmp_path / "s0" / "floor.csv", [{"xi": x, "per_pixel_mean_delta1": 0.44, "per_pixel_mean_abs_rel": 0.45}
                                              for x in (0.0, 0.5, 1.0)])  # fmt: skip
    out = tmp_path / "out"
    assert zero_shot.main(["--over-seeds", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)]) == 0
    lines = (out / "seeds.md").read_text().splitlines()
    assert lines[2] == "| darswin-unet | medium | 2 | 0.710 (0.690–0.730) | 0.650 (0.650–0.650) |"
    assert lines[-1] == ("| medium | 0.710 (2) | cnn-unet 0.750 (2) | −0.040 | −0.030 −0.050 | no | 0.650 | "
                         "cnn-unet 0.600 | +0.050 | yes |")  # fmt: skip
    goal = list(csv.DictReader((out / "goal.csv").open()))
    assert goal[0]["paired_in_band_gaps"] == "-0.0300 -0.0500" and goal[0]["in_band_within_margin"] == "no"
    assert len(list(csv.DictReader((out / "seeds_xi.csv").open()))) == 10  # 2 models x 5 ξ
    assert (out / "seeds_delta1.png").stat().st_size > 1000
    capsys.readouterr()
    assert zero_shot.main(["--over-seeds", str(tmp_path / "s0"), str(tmp_path / "s0"), "--out", str(out)]) == 2
    assert "is given twice" in capsys.readouterr().err
    assert zero_shot.main(["--over-seeds", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "no zero_shot.csv there" in capsys.readouterr().err
    assert zero_shot.main(["--over-seeds", str(tmp_path / "s0"), "--models", "swin-unet", "--out", str(out)]) == 2
    assert "no rows of the models and bands asked for" in capsys.readouterr().err
    # A seed evaluated at other lenses would average another statistic; one with no ξ in the band has none.
    write_csv(tmp_path / "s2" / "zero_shot.csv", _seed_rows("cnn-unet", "medium", 0.7, 0.6)[1:])  # no ξ = 0
    assert zero_shot.main(["--over-seeds", str(tmp_path / "s0"), str(tmp_path / "s2"), "--out", str(out)]) == 2
    assert "cnn-unet / medium was evaluated at other test ξ in" in capsys.readouterr().err
    write_csv(tmp_path / "s3" / "zero_shot.csv", _seed_rows("cnn-unet", "medium", 0.7, 0.6)[:3])  # none in band
    assert zero_shot.main(["--over-seeds", str(tmp_path / "s3"), "--out", str(out)]) == 2
    assert "has no test ξ of cnn-unet / medium inside its band" in capsys.readouterr().err


def test_seed_labels_name_each_model_once_with_its_seed_counts_over_all_bands():
    rows = [{"model": "darswin-unet", "band": b, "seeds": n} for b, n in (("low", 3), ("medium", 2), ("high", 3))]
    rows += [{"model": "cnn-unet", "band": b, "seeds": 1} for b in ("low", "medium")]
    assert zero_shot._seed_labels(rows) == {"darswin-unet": "darswin-unet (2-3 seeds)", "cnn-unet": "cnn-unet (1 seed)"}


def test_collect_reads_empty_floor_cells_as_nan(tmp_path):
    # floor.csv rows kept from an evaluation before the scale-aware floors have those cells empty
    ev = tmp_path / "darswin-unet-medium" / "eval"
    ev.mkdir(parents=True)
    write_csv(ev / "metrics.csv", [{"xi": 0.6, "delta1": 0.7, "abs_rel": 0.2}])
    (ev / "floor.csv").write_text("xi,per_pixel_mean_delta1,per_image_median_delta1\n0.5,0.44,\n0.6,0.43,0.45\n")
    rows, floor = zero_shot.collect(tmp_path, ["darswin-unet"], ["medium"], [0.6])
    assert len(rows) == 1 and floor[1] == {"xi": 0.6, "per_pixel_mean_delta1": 0.43, "per_image_median_delta1": 0.45}
    assert floor[0]["per_pixel_mean_delta1"] == 0.44 and math.isnan(floor[0]["per_image_median_delta1"])
