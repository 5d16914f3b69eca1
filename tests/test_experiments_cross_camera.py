"""The cross-camera experiment's driver (darswin_jax.experiments.cross_camera): its plan, its table and figure, and a
one-step smoke run through two cameras (the full experiment is not run here)."""

import csv

import numpy as np
import pytest

from darswin_jax import data
from darswin_jax.experiments import cross_camera

ROWS = [
    {"model": m, "train_camera": "kitti360-02", "test_camera": c, "step": 1, "delta1": d, "abs_rel": a,
     "rmse": 1.0, "n_images": 4}
    for m, c, d, a in (("darswin-unet", "kitti360-02", 0.71, 0.2), ("darswin-unet", "woodscape-fv", 0.65, 0.25),
                       ("cnn-unet", "kitti360-02", 0.75, 0.18), ("cnn-unet", "woodscape-fv", 0.5, 0.4))
]  # fmt: skip


def test_dry_run_prints_the_plan(tmp_path, capsys):
    argv = ["--dry-run", "--root", str(tmp_path), "--cameras", "woodscape-fv", "unified-0.6", "--models", "cnn-unet"]
    assert cross_camera.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[:3] == [
        f"render {c} → {tmp_path / 'data' / c}" for c in ("kitti360-02", "woodscape-fv", "unified-0.6")
    ]
    assert lines[3] == f"train cnn-unet through kitti360-02 → {tmp_path / 'cnn-unet-kitti360-02'}"
    assert len(lines) == 7 and not any(tmp_path.iterdir())
    # Every camera is one the fisheye-folder command renders, and the KB ones are the lens zero-shot's.
    assert set(cross_camera.CAMERAS) >= {"kitti360-02", "kitti360-03", "woodscape-fv", "unified-0.6"}
    assert sum(v.startswith("kb:") for v in cross_camera.CAMERAS.values()) == 3


def test_table_and_figure_from_rows(tmp_path):
    paths = cross_camera.write_outputs(ROWS, tmp_path)
    assert [p.name for p in paths] == ["cross_camera.csv", "table.md", "delta1.png"] and paths[2].is_file()
    table = (tmp_path / "table.md").read_text().splitlines()
    assert table[0] == "| model | kitti360-02 * | woodscape-fv |"
    assert table[2] == "| darswin-unet | 0.710 / 0.200 | 0.650 / 0.250 |"
    (tmp_path / "table.md").unlink()
    assert cross_camera.main(["--plot-only", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "table.md").read_text().splitlines()[3] == "| cnn-unet | 0.750 / 0.180 | 0.500 / 0.400 |"


@pytest.mark.slow
def test_smoke_run_trains_once_and_scores_every_camera(tmp_path, monkeypatch):
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    argv = ["--models", "cnn-unet", "--cameras", "unified-0.6", "--root", str(tmp_path / "root"), "--out",
            str(tmp_path / "out"), "--count", "8", "--scale", "0.05", "--panorama-height", "32", "--steps", "1",
            "--batch-size", "2", "--no-progress"]  # fmt: skip
    assert cross_camera.main(argv) == 0
    with open(tmp_path / "out" / "cross_camera.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["model"], r["train_camera"], r["test_camera"]) for r in rows] == [
        ("cnn-unet", "kitti360-02", "kitti360-02"), ("cnn-unet", "kitti360-02", "unified-0.6"),
        ("floor: constant", "kitti360-02", "kitti360-02"), ("floor: image median", "kitti360-02", "kitti360-02"),
        ("floor: constant", "kitti360-02", "unified-0.6"), ("floor: image median", "kitti360-02", "unified-0.6"),
    ]  # fmt: skip
    assert all(0 <= float(r["delta1"]) <= 1 and int(r["n_images"]) >= 1 for r in rows)
    # The floors by brute force: the constant best for δ1 on the training camera's training split (searched on a
    # fine grid here), and each image's own median, scored per image over its valid pixels.
    folders = {c: tmp_path / "root" / "data" / c for c in ("kitti360-02", "unified-0.6")}
    train_depth, train_mask = cross_camera._stacked(data.open_source(str(folders["kitti360-02"])), "train", 64, 175.0)

    def delta1(pred, depth, mask):
        per = []
        for p, d, m in zip(pred, depth, mask & (depth > 0), strict=True):
            if m.any():
                per.append(np.mean(np.maximum(p[m] / d[m], d[m] / p[m]) < 1.25))
        return float(np.mean(per))

    grid = np.exp(np.linspace(np.log(0.3), np.log(8.0), 400))
    best = max(grid, key=lambda c: delta1(np.full(train_depth.shape, c), train_depth, train_mask))
    by = {(r["model"], r["test_camera"]): float(r["delta1"]) for r in rows}
    for camera, folder in folders.items():
        depth, mask = cross_camera._stacked(data.open_source(str(folder)), "test", 64, 175.0)
        assert by["floor: constant", camera] == pytest.approx(delta1(np.full(depth.shape, best), depth, mask), abs=0.02)
        medians = np.stack([np.full(d.shape, np.median(d[m & (d > 0)])) for d, m in zip(depth, mask, strict=True)])
        assert by["floor: image median", camera] == pytest.approx(delta1(medians, depth, mask), abs=1e-5)
    # A second call reuses the folders, the run and its scores.
    stamp = (tmp_path / "root" / "cnn-unet-kitti360-02" / "cross_camera" / "unified-0.6.json").stat().st_mtime_ns
    assert cross_camera.main(argv) == 0
    assert (
        tmp_path / "root" / "cnn-unet-kitti360-02" / "cross_camera" / "unified-0.6.json"
    ).stat().st_mtime_ns == stamp
