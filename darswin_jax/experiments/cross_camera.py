"""Zero-shot across real cameras as one command: render the built-in scenes through each camera's published
calibration into native fisheye folders, train each model through one camera, score it through every camera, and
write the table and figure.

    python -m darswin_jax.experiments.cross_camera --out docs/results/cross_camera     # the whole experiment
    python -m darswin_jax.experiments.cross_camera --dry-run                           # print the plan only
    python -m darswin_jax.experiments.cross_camera --plot-only --out DIR               # redraw from DIR's CSV

The cameras (`CAMERAS`): KITTI-360 image_02 and image_03 (MEI), WoodScape FV (radial_poly), the three published
Kannala-Brandt calibrations docs/lenses.md scores (TUM VI, RealSense T265, UZH-FPV cam0) and the unified lens at
ξ = 0.6 (the built-in data's medium band). Every camera's folder holds the same scenes (scene seed, image i is scene
i, the same yaw), so the cameras differ only in their lenses and sensors, and every folder's split is the same set of
test scenes. The models (`DEFAULT_MODELS`): DarSwin-Unet, the Cartesian Swin-Unet baseline and the CNN U-Net, each
with train.py's default recipe (`train.recipes.DEFAULT`, each model's CPU config) from scratch (`--init-from none`:
the built-in pre-training applies to the built-in scenes, not to --data), through the `--train-camera` folder.

Beside the models, the image-blind floors through every camera (`FLOORS`: the constant depth best for δ1 on the
training camera's training split, and each test image's own median depth), so that a camera whose pixels are harder
(WoodScape's circle cut above and below) shows as such.

Everything lands in --root (default runs/cross_camera): data/<camera>/ (the folders), <model>-<train camera>/ (the
runs; a finished run is reused, an interrupted one resumed), its cross_camera/<camera>.json (each score, reused) and
floor/<camera>.json (the floors, reused).
Outputs in --out: cross_camera.csv (model, train camera, test camera, the metrics), table.md (δ1 and AbsRel per test
camera, the training camera marked) and delta1.png (δ1 per test camera, one bar per model).
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from darswin_jax.data.fisheye_synth import KB_CALIBRATIONS
from darswin_jax.experiments import write_csv
from darswin_jax.lens import DEFAULT_FOV_DEG

__all__ = ["CAMERAS", "DEFAULT_MODELS", "FLOORS", "floor_rows", "main", "plan", "plot", "run_model", "table_markdown"]

# label: `fisheye-folder --camera` value (the KB values as docs/results/lens_zero_shot scores them).
CAMERAS = {
    "kitti360-02": "kitti360-02",
    "kitti360-03": "kitti360-03",
    "woodscape-fv": "woodscape-fv",
    **KB_CALIBRATIONS,
    "unified-0.6": "unified:0.6",
}
DEFAULT_MODELS = ("darswin-unet", "swin-unet", "cnn-unet")
# The folders' size: 300 scenes as the built-in data; a quarter of each sensor (the model reads 64 px anyway).
# A lens spec's camera (the KB and unified ones) is LENS_SPEC_PX x LENS_SPEC_PX px before that scale.
IMAGES, SCALE, LENS_SPEC_PX = 300, 0.25, 1600
METRICS = ("delta1", "abs_rel", "rmse", "n_images")


def train_args(steps: int | None = None, batch_size: int | None = None) -> list[str]:
    """train.py flags besides --model, --data and --workdir: the default recipe from scratch."""
    from darswin_jax.train.recipes import DEFAULT as q

    steps = steps or q.steps
    warmup = q.warmup_steps if steps == q.steps else min(q.warmup_steps, steps // 10)  # as train.py caps it
    return ["--steps", str(steps), "--batch-size", str(batch_size or q.batch_size), "--optimizer", q.optimizer,
            "--lr", str(q.lr), "--warmup-steps", str(warmup), "--augment", q.augment,
            "--init-from", "none"]  # fmt: skip


def plan(models: Sequence[str], train_camera: str, cameras: Sequence[str], root: pathlib.Path) -> list[str]:
    """The work, one line each: the folders to render, the runs to train, the scores to compute."""
    lines = [f"render {c} → {root / 'data' / c}" for c in cameras]
    for m in models:
        lines.append(f"train {m} through {train_camera} → {root / f'{m}-{train_camera}'}")
        lines += [f"  score {m} through {c}" for c in cameras]
    return lines


def make_folders(cameras: Sequence[str], root: pathlib.Path, *, count: int, scale: float, panorama_height: int,
                 seed: int, progress: bool) -> dict[str, pathlib.Path]:  # fmt: skip
    """Each camera's folder under root/data (rendered once; a folder with its done-marker is reused)."""
    from darswin_jax.data.fisheye_synth import write_fisheye_folder

    out = {}
    for label in cameras:
        folder = root / "data" / label
        done = folder / ".cross_camera.json"
        settings = {"camera": CAMERAS[label], "count": count, "scale": scale, "panorama_height": panorama_height,
                    "seed": seed}  # fmt: skip
        if not done.is_file() or json.loads(done.read_text()) != settings:
            spec = CAMERAS[label]
            size = (LENS_SPEC_PX,) * 2 if ":" in spec and not spec.startswith("opencv:") else None
            write_fisheye_folder(spec, folder, count=count, seed=seed, scale=scale, image_size=size,
                                 panorama_height=panorama_height, progress=progress)  # fmt: skip
            done.write_text(json.dumps(settings))
        out[label] = folder
    return out


def run_model(model: str, train_camera: str, folders: dict[str, pathlib.Path], root: pathlib.Path,
              args: list[str], *, progress: bool = True) -> list[dict]:  # fmt: skip
    """Train (or resume, or reuse) `model` through the train camera's folder, then score it through every folder;
    → one row per test camera."""
    from darswin_jax.experiments import train_once
    from darswin_jax.train.evaluate import evaluate_run

    workdir = root / f"{model}-{train_camera}"
    argv = ["--model", model, "--data", str(folders[train_camera]), *args]
    train_once(
        workdir,
        argv,
        workdir / "cross_camera.json",
        "cross_camera",
        f"{model} through {train_camera}",
        progress=progress,
    )
    rows = []
    for label, folder in folders.items():
        saved = workdir / "cross_camera" / f"{label}.json"
        if saved.is_file():
            row = json.loads(saved.read_text())
        else:
            res = evaluate_run(workdir, data=str(folder), progress=progress, floor=False)
            cam = res["cameras"][-1]  # one camera per folder
            row = {"model": model, "train_camera": train_camera, "test_camera": label, "step": res["step"],
                   **{k: cam[k] for k in METRICS}}  # fmt: skip
            saved.parent.mkdir(parents=True, exist_ok=True)
            saved.write_text(json.dumps(row, indent=1) + "\n")
        rows.append(row)
    return rows


# The image-blind floors scored beside the models, as rows of their own (docs/data.md#the-image-blind-floor): the
# constant depth best for δ1 on the training camera's training split, and each test image's own median depth (the
# best a predictor that knows only each image's scale does).
FLOORS = ("floor: constant", "floor: image median")


def _stacked(source, split: str, size: int, fov_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(depth, mask) of every image of a fisheye folder's split in the model's view, stacked."""
    from darswin_jax.data.fisheye_folders import native_batches

    batches = [b for group in native_batches(source, split, size=size, fov_deg=fov_deg).values() for b in group]
    return np.concatenate([b["depth"] for b in batches]), np.concatenate([b["mask"] for b in batches])


def floor_rows(train_camera: str, folders: dict[str, pathlib.Path], root: pathlib.Path, *, size: int = 64,
               fov_deg: float = DEFAULT_FOV_DEG) -> list[dict]:  # fmt: skip
    """The FLOORS through every camera's test split, two rows per camera (reused from root/floor/<camera>.json)."""
    from darswin_jax import data
    from darswin_jax.data.floor import best_constant, per_image_median, score

    constant = None
    rows = []
    for label, folder in folders.items():
        saved = root / "floor" / f"{label}.json"
        if saved.is_file():
            rows += json.loads(saved.read_text())
            continue
        if constant is None:
            constant = best_constant(*_stacked(data.open_source(str(folders[train_camera])), "train", size, fov_deg),
                                     "delta1")  # fmt: skip
        depth, mask = _stacked(data.open_source(str(folder)), "test", size, fov_deg)
        preds = {FLOORS[0]: np.full(depth.shape, constant, np.float32), FLOORS[1]: per_image_median(depth, mask)}
        scored = []
        for name, pred in preds.items():
            m = score(pred, depth, mask)
            scored.append({"model": name, "train_camera": train_camera, "test_camera": label, "step": 0,
                           **{k: m[k] for k in METRICS}})  # fmt: skip
        saved.parent.mkdir(parents=True, exist_ok=True)
        saved.write_text(json.dumps(scored, indent=1) + "\n")
        rows += scored
    return rows


def table_markdown(rows: list[dict]) -> str:
    """δ1 / AbsRel per model (rows) and test camera (columns), the training camera's column marked with *."""
    cameras = list(dict.fromkeys(r["test_camera"] for r in rows))
    models = list(dict.fromkeys(r["model"] for r in rows))
    trained = {r["model"]: r["train_camera"] for r in rows}
    by = {(r["model"], r["test_camera"]): r for r in rows}
    head = ["model"] + [c + (" *" if c in trained.values() else "") for c in cameras]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in models:
        cells = [f"{float(by[m, c]['delta1']):.3f} / {float(by[m, c]['abs_rel']):.3f}" if (m, c) in by else ""
                 for c in cameras]  # fmt: skip
        out.append("| " + " | ".join([m, *cells]) + " |")
    note = "δ1 / AbsRel; * the training camera."
    if any(m in FLOORS for m in models):
        note += " Floors: image-blind predictors (the best constant depth of the training camera's training split; "
        note += "each test image's own median depth)."
    return "\n".join(out) + f"\n\n{note}\n"


def plot(rows: list[dict], out: pathlib.Path) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cameras = list(dict.fromkeys(r["test_camera"] for r in rows))
    models = [m for m in dict.fromkeys(r["model"] for r in rows) if m not in FLOORS]
    floors = [m for m in FLOORS if any(r["model"] == m for r in rows)]
    by = {(r["model"], r["test_camera"]): float(r["delta1"]) for r in rows}
    fig, ax = plt.subplots(figsize=(max(6.4, 1.2 * len(cameras) + 2), 4.0), dpi=120)
    width = 0.8 / max(len(models), 1)
    for i, m in enumerate(models):
        xs = [j + (i - (len(models) - 1) / 2) * width for j, c in enumerate(cameras) if (m, c) in by]
        ax.bar(xs, [by[m, c] for c in cameras if (m, c) in by], width, label=m, color=f"C{i}")
    for m, style in zip(floors, ("-", ":"), strict=False):  # a line across each camera's bars
        for j, c in enumerate(cameras):
            if (m, c) in by:
                ax.hlines(by[m, c], j - 0.42, j + 0.42, colors="k", linestyles=style, label=m if j == 0 else None)
    trained = {r["train_camera"] for r in rows}
    ax.set_xticks(range(len(cameras)), [c + (" (train)" if c in trained else "") for c in cameras], rotation=20,
                  ha="right", fontsize=8)  # fmt: skip
    ax.set_ylabel("δ1 (higher is better)")
    ax.set_title("trained through one camera, scored through each")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # beside the axes, off the bars
    fig.tight_layout()
    path = out / "delta1.png"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_outputs(rows: list[dict], out: pathlib.Path) -> list[pathlib.Path]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(table_markdown(rows))
    return [write_csv(out / "cross_camera.csv", rows), out / "table.md", plot(rows, out)]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m darswin_jax.experiments.cross_camera",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS))
    p.add_argument("--train-camera", default="kitti360-02", choices=sorted(CAMERAS))
    p.add_argument("--cameras", nargs="+", default=list(CAMERAS), choices=sorted(CAMERAS), help="test cameras")
    p.add_argument("--root", default="runs/cross_camera")
    p.add_argument("--out", default="docs/results/cross_camera")
    p.add_argument("--count", type=int, default=IMAGES, help=f"images per camera folder (default {IMAGES})")
    p.add_argument("--scale", type=float, default=SCALE, help=f"camera resize of the folders (default {SCALE})")
    p.add_argument("--panorama-height", type=int, default=512)
    p.add_argument("--seed", type=int, default=0, help="scene seed of the folders")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument("--batch-size", type=int, default=None, help="training batch (default: the recipe's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="a model config override passed to train.py (smoke tests)")  # fmt: skip
    p.add_argument("--dry-run", action="store_true", help="print the plan, do nothing")
    p.add_argument("--plot-only", action="store_true", help="redraw table.md and delta1.png from --out's CSV")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    root, out = pathlib.Path(args.root), pathlib.Path(args.out)
    cameras = list(dict.fromkeys([args.train_camera, *args.cameras]))
    if args.plot_only:
        with open(out / "cross_camera.csv") as f:
            rows = list(csv.DictReader(f))
        for path in write_outputs(rows, out):
            print(f"wrote {path}")
        return 0
    if args.dry_run:
        print("\n".join(plan(args.models, args.train_camera, cameras, root)))
        return 0
    progress = not args.no_progress
    folders = make_folders(cameras, root, count=args.count, scale=args.scale, panorama_height=args.panorama_height,
                           seed=args.seed, progress=progress)  # fmt: skip
    extra = train_args(args.steps, args.batch_size) + [a for o in args.overrides for a in ("--set", o)]
    rows = []
    for model in args.models:
        rows += run_model(model, args.train_camera, folders, root, extra, progress=progress)
    rows += floor_rows(args.train_camera, folders, root)
    for path in write_outputs(rows, out):
        print(f"wrote {path}")
    print(table_markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
