"""Evaluation over the fixed-ξ test sets (docs/reference.md#evaluation; the paper's fig. 9): metrics per ξ, CSV/JSON,
plots; and over fixed-lens test sets of other lens families (docs/lenses.md#evaluation).

For each run: rebuild the model from its checkpoint, predict every image of the test set at each ξ (yaw 0), average
the per-image metrics over images with valid pixels, write <workdir>/eval/metrics.csv and metrics.json (one row per
ξ) and plot δ1 and AbsRel against ξ with the training band shaded, and the run's learning curve (eval/curve.png).
Every metric is also reported median-scaled (columns abs_rel_med, ..., silog_med; `metrics.evaluation_metrics`),
with the scale-aware floors beside it, and plotted in delta1_med_vs_xi.png and abs_rel_med_vs_xi.png: the gap
between a run's metric and median-scaled curves is what it gets wrong of the scenes' absolute scale.
Several runs go on one plot to compare them.
With `lenses`, each lens gets its test set too (rendered like the ξ sets), scored and floored alike, written to
<workdir>/eval/lens_metrics.csv (and metrics.json's "lenses") and drawn in lens_delta1.png.
"""

from __future__ import annotations

import csv
import json
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from darswin_jax import lens, lens_text
from darswin_jax._progress import Progress
from darswin_jax.data.bands import TEST_XIS
from darswin_jax.data.floor import FLOOR_PREDICTORS, MEDIAN_FLOOR_PREDICTORS
from darswin_jax.metrics import MEDIAN_METRIC_NAMES, MEDIAN_SUFFIX, METRIC_NAMES
from darswin_jax.models.io import load_run, require_depth_run
from darswin_jax.rundir import RunConfig, load_run_config, resolve_workdir
from darswin_jax.train.inference import Predictor, data_mesh, evaluate_batches, evaluate_test_set

__all__ = [
    "EvalResult",
    "benchmark_render_options",
    "evaluate_run",
    "evaluate_runs",
    "named_lens",
    "evaluate_cameras",
    "plot_camera_metrics",
    "plot_lens_metrics",
    "plot_metrics",
    "plot_training_curve",
    "write_metrics",
]

# metrics.csv: the columns it always had, then the median-scaled metrics (abs_rel_med, ..., silog_med).
COLUMNS = ("xi", *METRIC_NAMES, "n_images", *MEDIAN_METRIC_NAMES)


# The image-blind floor drawn beside each run (its predictors: data.floor.FLOOR_PREDICTORS, and beside the
# median-scaled scores MEDIAN_FLOOR_PREDICTORS): metrics and yaws per training panorama.
FLOOR_METRICS = ("delta1", "abs_rel")
FLOOR_YAWS = 2
TEST_RENDER_SIZE = 512
# floor.csv: the metric floors as they always were, then the scale-aware ones: the per-image median constant
# (per_image_median_delta1, per_image_median_abs_rel: it is its own median-scaled score) and the median-scaled
# mean map (per_pixel_mean_delta1_med, per_pixel_mean_abs_rel_med).
# Each column is (predictor, the key of its score in the predictor's `image_blind_floor` entry).
_METRIC_FLOORS = tuple((p, m) for p in FLOOR_PREDICTORS for m in FLOOR_METRICS)
_MEDIAN_FLOORS = tuple(
    (p, m if p == "per_image_median" else m + MEDIAN_SUFFIX) for p in MEDIAN_FLOOR_PREDICTORS for m in FLOOR_METRICS
)
FLOOR_COLUMNS = ("xi", *(f"{p}_{k}" for p, k in _METRIC_FLOORS + _MEDIAN_FLOORS))
# lens_metrics.csv: one row per lens, its metrics and (when scored) its floors; the median-scaled columns last.
LENS_COLUMNS = ("label", "lens", *METRIC_NAMES, "n_images", *(f"{p}_{k}" for p, k in _METRIC_FLOORS),
                *MEDIAN_METRIC_NAMES, *(f"{p}_{k}" for p, k in _MEDIAN_FLOORS))  # fmt: skip
# metrics.csv of a fisheye folder's evaluation: one row per camera (and "all"); the median-scaled columns last.
CAMERA_COLUMNS = ("camera", "lens", *METRIC_NAMES, "n_images", *MEDIAN_METRIC_NAMES)


def named_lens(text: str) -> tuple[str, lens.RadialLens]:
    """`[LABEL=]SPEC` → (label, lens): SPEC as `lens_text.lens_from_spec` reads it, the label defaulting to SPEC."""
    label, sep, spec = str(text).partition("=")
    if not sep:
        label, spec = "", label
    curve = lens_text.lens_from_spec(spec)
    return (label.strip() or spec.strip()), curve


class EvalResult(dict):
    """{"workdir", "label", "step", "xi_range", "rows": [{xi, abs_rel, ..., n_images, abs_rel_med, ...}, ...],
    "floor": [{xi, constant_delta1, constant_abs_rel, per_pixel_mean_delta1, per_pixel_mean_abs_rel,
    per_image_median_delta1, per_image_median_abs_rel, per_pixel_mean_delta1_med, per_pixel_mean_abs_rel_med}, ...],
    "lenses": [{label, lens, abs_rel, ..., n_images, constant_delta1, ...}, ...] (with lenses only),
    "lens_family" (for a run trained on one), "options": {"data", "num_images", "render_size"} (what was scored)}."""


def _check_xis(xis: Sequence[float]) -> list[float]:
    out = []
    for x in xis:
        x = float(x)
        if not np.isfinite(x) or not 0.0 <= x <= 1.0:
            raise ValueError(f"test ξ must be in [0, 1] (unified lens, FOV {lens.DEFAULT_FOV_DEG:g}°), got {x}")
        out.append(x)
    if not out:
        raise ValueError("no test ξ given")
    return out


def evaluate_run(
    workdir: str | os.PathLike | None,
    xis: Sequence[float] = TEST_XIS,
    *,
    data: str | None = None,
    scenes: str | None = None,
    num_images: int | None = None,
    batch_size: int = 8,
    step: int | None = None,
    label: str | None = None,
    progress: bool = True,
    floor: bool = True,
    render_size: int | None = None,
    lenses: Sequence[str | lens.RadialLens | tuple[str, lens.RadialLens]] = (),
    auto_lens: bool = False,
    lens_model: str | os.PathLike | None = None,
    level: bool = False,
) -> EvalResult:
    """Metrics of one run's checkpoint on the test sets at `xis`.

    data: the panorama source (default: the run's own); scenes: the built-in scenes' style to test a run trained on
    built-in scenes on ("random", "heldout", "classic"; default its own); num_images: use only the first N test
    images; floor: also
    score the image-blind floor at each ξ (`data.image_blind_floor`: the best constant and the per-pixel mean map
    of the training split, and the scale-aware per-image median constant and median-scaled mean map, cached after
    the first time), into the result's "floor" rows; render_size: the test
    fisheyes' render size before the resize (default TEST_RENDER_SIZE, the published 512, for every run);
    lenses: more test sets, one per lens (a `lens.RadialLens`, a `[LABEL=]SPEC` text or a (label, lens) pair),
    rendered, scored and floored like the ξ sets into the result's "lenses" rows. Every lens is checked against the
    run's FOV before anything is evaluated (ValueError naming the fold angle).
    auto_lens: also score every set with each image's lens estimated by the lens estimator `lens_model` (default
    runs/latest-lens), beside its calibrated score, into the result's "lens_auto" rows
    (`lens_estimation.score_estimated_lens`); without `lenses`, the sets of `lens_estimation.auto_test_lenses` are
    added.
    level: level each test image with its scene's recorded camera pitch and roll before predicting (the camera's
    gravity, as an IMU gives it; `darswin_jax.level`), scoring the pixels whose ray stays in the level view (their
    fraction is each row's "level_coverage"); built-in randomised scenes only, and not with auto_lens.
    """
    from darswin_jax import data as data_mod

    xis = _check_xis(xis)
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if num_images is not None and num_images < 1:
        raise ValueError(f"num_images must be >= 1, got {num_images}")
    path = resolve_workdir(workdir)
    if auto_lens:
        from darswin_jax.train import lens_estimation

        lenses = list(lenses) or lens_estimation.auto_test_lenses()
    elif lens_model is not None:
        raise ValueError("lens_model is the estimator of --lens auto: pass auto_lens=True (evaluate.py --lens auto)")
    named = [_named(x) for x in lenses]
    labels_seen = [name for name, _ in named]
    if len(set(labels_seen)) != len(labels_seen):  # rows and plot points are keyed by label
        raise ValueError(f"two test lenses share a label: {labels_seen}; name them with LABEL=SPEC")
    if level and auto_lens:
        raise ValueError("level: the lens estimator reads the tilted image; leave out --lens auto")
    require_depth_run(path)
    # Every lens against the run's FOV before the model is even loaded: a bad lens fails at once.
    fov = benchmark_render_options(load_run_config(path)).get("fov_deg", lens.DEFAULT_FOV_DEG)
    for _, curve in named:
        curve.check(fov)
    estimator = lens_estimation.load_estimator(lens_model) if auto_lens else None
    model, config, run, ck_step = load_run(path, step=step, fallback=step is None)
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    own = data is None or data == run.data
    if scenes is not None:  # another style of the built-in scenes (ValueError for a folder)
        options = scene_options(run, data, scenes)
    else:
        options = run.data_options if own else {}
    source = data_mod.open_source(data if data is not None else run.data, **{"progress": progress, **options})
    render = benchmark_render_options(run, render_size)
    tilt_of = _scene_tilts(source) if level else None
    if getattr(source, "native", False):  # a fisheye folder: scored through each image's own camera
        if named:
            raise ValueError("a fisheye folder is scored through its own cameras: --lens does not apply")
        cameras = evaluate_cameras(predictor, source, render, batch_size=batch_size, num_images=num_images,
                                   progress=progress, label=label or run.model)  # fmt: skip
        return EvalResult(
            workdir=str(path), label=label or _default_label(run, path), step=ck_step,
            xi_range=None if run.xi_range is None else list(run.xi_range), band=run.band, rows=[], floor=[],
            cameras=cameras, options={"data": data, "num_images": num_images, "cameras": True},
        )  # fmt: skip
    rows = []
    bar = Progress(len(xis), desc=f"evaluate {label or run.model}", unit="ξ", disable=not progress)
    for xi in xis:
        test = data_mod.test_set(source, xi, **render)
        tilts = None if tilt_of is None else tilt_of(test["index"])
        m = evaluate_test_set(predictor, test, batch_size=batch_size, num_images=num_images, tilts=tilts)
        rows.append({"xi": xi, **m})
        bar.update(1, xi=xi, delta1=round(m["delta1"], 3), abs_rel=round(m["abs_rel"], 3),
                   delta1_med=round(m["delta1_med"], 3))  # fmt: skip
    bar.close()

    def floor_row(curve) -> dict[str, float]:
        """The image-blind floors of one test lens (`data.image_blind_floor`, cached), as row columns."""
        f = data_mod.image_blind_floor(
            source,
            xi=curve,
            yaws_per_panorama=FLOOR_YAWS,
            size=render.get("size", 64),
            render_size=render["render_size"],
        )
        return {f"{p}_{k}": f[p][k] for p, k in _METRIC_FLOORS + _MEDIAN_FLOORS}

    floors = []
    if floor:
        bar = Progress(len(xis), desc="image-blind floor", unit="ξ", disable=not progress)
        for xi in xis:
            floors.append({"xi": xi, **floor_row(xi)})
            bar.update(1, xi=xi)
        bar.close()
    lens_rows = []
    if named:
        bar = Progress(len(named), desc=f"evaluate {label or run.model} on lenses", unit="lens", disable=not progress)
        for name, curve in named:
            # A unified lens gives back its ξ set, scored exactly as the ξ rows are.
            test = data_mod.test_set(source, curve, **render)
            tilts = None if tilt_of is None else tilt_of(test["index"])
            m = evaluate_test_set(
                predictor, test, batch_size=batch_size, num_images=num_images, curve=curve, tilts=tilts
            )
            row = {"label": name, "lens": lens_text.lens_spec(curve), **m}
            if floor:
                row.update(floor_row(curve))
            lens_rows.append(row)
            bar.update(1, lens=name, delta1=round(m["delta1"], 3))
        bar.close()
    auto_rows = []
    if estimator is not None:
        sets = [(f"xi={x:g}", x) for x in xis] + named
        calibrated = {f"xi={r['xi']:g}": r for r in rows} | {r["label"]: r for r in lens_rows}
        auto_rows = lens_estimation.score_estimated_lens(
            predictor, estimator, source, render, sets, calibrated=calibrated, batch_size=batch_size,
            num_images=num_images, progress=progress,
        )  # fmt: skip
    result = EvalResult(
        workdir=str(path),
        label=label or _default_label(run, path),
        step=ck_step,
        xi_range=None if run.xi_range is None else list(run.xi_range),
        band=run.band,
        rows=rows,
        floor=floors,
        options={
            "data": data,
            "num_images": num_images,
            "render_size": render["render_size"],
            **({} if scenes is None else {"scenes": scenes}),
            **({"level": True} if level else {}),
        },
    )
    if auto_rows:
        result["lens_auto"] = auto_rows
        result["lens_estimator"] = {"workdir": str(estimator[2]), "step": int(estimator[3])}
    # Only when used, so that a ξ-only evaluation writes the metrics.json it always has.
    if run.lens_family is not None:
        result["lens_family"] = run.lens_family
    if lens_rows:
        result["lenses"] = lens_rows
    return result


def evaluate_cameras(
    predictor: Predictor,
    source,
    render: dict[str, Any],
    *,
    batch_size: int = 8,
    num_images: int | None = None,
    progress: bool = True,
    label: str = "",
) -> list[dict[str, Any]]:
    """The metrics of a fisheye folder's test split (`data.native_batches`: each image through its own camera and
    lens), one row per camera, {camera, lens, metrics..., n_images}, then an "all" row over every image when there
    are several cameras."""
    from darswin_jax.data.fisheye_folders import native_batches

    n = len(source.split_indices("test")) if num_images is None else min(num_images, len(source.split_indices("test")))
    bar = Progress(n, desc=f"evaluate {label} on {source.key}", unit="image", disable=not progress)
    groups = native_batches(
        source, "test", batch_size=batch_size, limit=num_images, size=render.get("size", 64),
        fov_deg=render.get("fov_deg", lens.DEFAULT_FOV_DEG), **({"max_depth": render["max_depth"]}
                                                                 if "max_depth" in render else {}), progress=bar,
    )  # fmt: skip
    bar.close()
    rows = []
    for name, batches in groups.items():
        first = source.camera(int(batches[0]["index"][0])).lens  # float64, not the batch's float32
        try:
            spec = lens_text.lens_spec(first)
        except (ValueError, TypeError, KeyError):
            spec = repr(first)
        rows.append({"camera": name, "lens": spec, **evaluate_batches(predictor, batches)})
    if len(rows) > 1:
        every = [b for batches in groups.values() for b in batches]
        rows.append({"camera": "all", "lens": "", **evaluate_batches(predictor, every)})
    return rows


def plot_camera_metrics(results: Sequence[EvalResult], out_dir: str | os.PathLike) -> pathlib.Path:
    """camera_metrics.png: δ1 and AbsRel per camera, one bar per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys(r["camera"] for res in results for r in res.get("cameras", [])))
    fig, axes = plt.subplots(1, 2, figsize=(max(6.4, 1.4 * len(names) + 4), 4.0), dpi=120)
    width = 0.8 / max(len(results), 1)
    for ax, key, title in zip(axes, ("delta1", "abs_rel"), ("δ1 (higher is better)", "AbsRel (lower is better)"),
                              strict=True):  # fmt: skip
        for i, res in enumerate(results):
            by = {r["camera"]: r for r in res.get("cameras", [])}
            xs = [j + (i - (len(results) - 1) / 2) * width for j, n in enumerate(names) if n in by]
            ax.bar(xs, [by[n][key] for n in names if n in by], width, color=f"C{i}",
                   label=f"{res['label']} (step {res['step']})")  # fmt: skip
        ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "camera_metrics.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _named(item) -> tuple[str, lens.RadialLens]:
    if isinstance(item, str):
        return named_lens(item)
    if isinstance(item, tuple):
        name, curve = item
        return str(name), lens.host_lens(curve)
    curve = lens.host_lens(item)
    return lens_text.lens_spec(curve), curve


def benchmark_render_options(run: RunConfig, render_size: int | None = None) -> dict[str, Any]:
    """`data.test_set` render options for a run's test sets: its size, FOV and depth range, rendered at
    TEST_RENDER_SIZE (a fixed benchmark, whatever render size the run trained at) unless `render_size` says."""
    render = {k: v for k, v in run.loader_options.items() if k in ("size", "fov_deg", "max_depth")}
    render["render_size"] = TEST_RENDER_SIZE if render_size is None else int(render_size)
    return render


def _default_label(run: RunConfig, path: pathlib.Path) -> str:
    if run.lens_family is not None:
        return f"{run.model} ({run.config}, {run.lens_family})"
    if run.xi_range is None:  # trained on fisheye folders, each image through its own camera
        folders = [run.data] if isinstance(run.data, str) else list(run.data or [])
        return f"{run.model} ({run.config}, {' + '.join(pathlib.Path(f).name for f in folders)})"
    band = run.band if run.band else f"ξ∈[{run.xi_range[0]:g}, {run.xi_range[1]:g}]"
    return f"{run.model} ({run.config}, {band})"


def write_metrics(result: EvalResult, out_dir: str | os.PathLike) -> tuple[pathlib.Path, pathlib.Path]:
    """metrics.csv (one row per ξ: xi, abs_rel, sq_rel, rmse, rmse_log, delta1..3, log10, silog, n_images, then the
    median-scaled abs_rel_med, ..., silog_med) and metrics.json (the same rows plus the run's label, step and
    training ξ range) in `out_dir`; floor.csv with the floors (FLOOR_COLUMNS), and lens_metrics.csv (one row per
    lens: label, lens spec, the metrics, its floors, then the median-scaled ones) when there are any. A column a row
    lacks (a row kept from an evaluation before the median-scaled scores) is left empty."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "metrics.csv", out / "metrics.json"
    cameras = "cameras" in result  # a fisheye folder: one row per camera
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, CAMERA_COLUMNS if cameras else COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(result["cameras"] if cameras else result["rows"])
    json_path.write_text(json.dumps(dict(result), indent=2) + "\n")
    if result.get("floor"):
        with open(out / "floor.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, FLOOR_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(result["floor"])
    if result.get("lenses"):
        with open(out / "lens_metrics.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, LENS_COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(result["lenses"])
    if result.get("lens_auto"):
        from darswin_jax.train.lens_estimation import AUTO_COLUMNS

        with open(out / "lens_auto.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, AUTO_COLUMNS, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(result["lens_auto"])
    return csv_path, json_path


def _keep_previous(result: EvalResult, out_dir: pathlib.Path) -> EvalResult:
    """`result` with the rows of the metrics.json already in `out_dir` that it does not replace (other ξ, floors,
    lenses), when that file scored the same checkpoint step with the same options: evaluating a few ξ then leaves the
    others' scores in place. Otherwise (another step, data, image count or render size; or no file) `result`."""
    path = out_dir / "metrics.json"
    if "cameras" in result:  # a fisheye folder's scores are one set: nothing to keep
        return result
    try:
        previous = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return result
    same = isinstance(previous, dict) and all(previous.get(k) == result[k] for k in ("step", "options"))
    if not same:
        return result

    def merged(key: str, name: str) -> dict:
        """{row[name]: row}: the previous rows this evaluation did not replace, then its own."""
        new = {r[name]: r for r in result.get(key, [])}
        return {r[name]: r for r in previous.get(key, []) if r[name] not in new} | new

    by_xi = {key: [row for _, row in sorted(merged(key, "xi").items())] for key in ("rows", "floor")}
    out = EvalResult(result, **by_xi)
    if result.get("lenses") or previous.get("lenses"):
        out["lenses"] = list(merged("lenses", "label").values())
    return out


def _in_band_floor(result: EvalResult) -> float | None:
    """The per-pixel mean-map floor δ1 at the evaluated ξ nearest the middle of the run's training band."""
    xi_range = load_run_config(pathlib.Path(result["workdir"])).xi_range
    floors = result.get("floor") or []
    if xi_range is None or not floors:
        return None
    mid = (xi_range[0] + xi_range[1]) / 2
    return min(floors, key=lambda f: abs(f["xi"] - mid))["per_pixel_mean_delta1"]


def plot_training_curve(
    workdir: str | os.PathLike, out: str | os.PathLike, *, floor_delta1: float | None = None
) -> pathlib.Path | None:
    """A run's learning curve into `out`: validation δ1 and AbsRel, and the training loss (logged batches and a
    running mean), against step, from its metrics.jsonl (None when it has no validation rows)."""
    records = pathlib.Path(workdir) / "metrics.jsonl"
    recs = [json.loads(line) for line in records.read_text().splitlines() if line.strip()] if records.is_file() else []
    val = np.asarray([(r["step"], r["val_delta1"], r["val_abs_rel"]) for r in recs if "val_delta1" in r])
    loss = np.asarray([(r["step"], r["loss"]) for r in recs if "loss" in r])
    if not len(val) or not len(loss):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    a.plot(val[:, 0], val[:, 1], "o-", ms=3, label="validation δ1")
    a.plot(val[:, 0], val[:, 2], "s-", ms=3, label="validation AbsRel")
    if floor_delta1 is not None:
        a.axhline(floor_delta1, ls="--", color="0.4", label="δ1 of the per-pixel mean map (in-band test ξ)")
    k = min(20, len(loss))
    b.plot(loss[:, 0], loss[:, 1], color="0.8", lw=0.8, label="logged batch")
    b.plot(loss[k - 1 :, 0], np.convolve(loss[:, 1], np.ones(k) / k, "valid"), label=f"running mean of {k}")
    a.set(xlabel="step", title="validation (held-out fisheyes in the band)")
    b.set(xlabel="step", ylabel="training SILog", title="training loss")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


# The plots of plot_metrics: (key, y label, file, the floors drawn dashed as (floor column, style, legend text), the
# key of the faint companion curve drawn per run or None).
_NAN = float("nan")
_PLOTS = (
    ("delta1", "δ1 (higher is better)", "delta1_vs_xi.png",
     (("constant_delta1", ":", "best constant"), ("per_pixel_mean_delta1", "--", "mean map")), None),
    ("abs_rel", "AbsRel (lower is better)", "abs_rel_vs_xi.png",
     (("constant_abs_rel", ":", "best constant"), ("per_pixel_mean_abs_rel", "--", "mean map")), None),
    ("delta1_med", "median-scaled δ1 (higher is better)", "delta1_med_vs_xi.png",
     (("per_image_median_delta1", ":", "per-image median constant"),
      ("per_pixel_mean_delta1_med", "--", "mean map, median-scaled")), "delta1"),
    ("abs_rel_med", "median-scaled AbsRel (lower is better)", "abs_rel_med_vs_xi.png",
     (("per_image_median_abs_rel", ":", "per-image median constant"),
      ("per_pixel_mean_abs_rel_med", "--", "mean map, median-scaled")), "abs_rel"),
)  # fmt: skip


def plot_metrics(results: Sequence[EvalResult], out_dir: str | os.PathLike) -> list[pathlib.Path]:
    """delta1_vs_xi.png and abs_rel_vs_xi.png: one line per run, its training ξ band shaded in its colour, the
    image-blind floors dashed; delta1_med_vs_xi.png and abs_rel_med_vs_xi.png: the same median-scaled, beside the
    scale-aware floors, each run's metric curve faint in its colour (the gap is its error of absolute scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, ylabel, fname, floor_lines, faint in _PLOTS:
        fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
        for i, res in enumerate(results):
            color = f"C{i}"
            if res.get("xi_range") is not None:  # a lens-family run has no ξ band
                lo, hi = res["xi_range"]
                ax.axvspan(lo, hi if hi > lo else lo + 0.005, color=color, alpha=0.15, lw=0)
            xs = [r["xi"] for r in res["rows"]]
            # .get: rows kept from an evaluation before the median-scaled scores lack them (a gap in the line)
            ys = [r.get(key, _NAN) for r in res["rows"]]
            ax.plot(xs, ys, "o-", color=color, ms=3.5, label=f"{res['label']} (step {res['step']})")
            if faint is not None:
                ys = [r.get(faint, _NAN) for r in res["rows"]]
                text = "faint: the same without scaling" if i == 0 else None  # one legend entry for all runs
                ax.plot(xs, ys, "-", color=color, lw=1.0, alpha=0.4, label=text)
        floor = next((r["floor"] for r in results if r.get("floor")), None)
        if floor:  # the runs share the data, so one floor: dashed reference lines
            xs = [r["xi"] for r in floor]
            for column, style, text in floor_lines:
                ys = [r.get(column, _NAN) for r in floor]
                ax.plot(xs, ys, style, color="0.35", lw=1.2, label=f"image-blind floor: {text}")
        ax.set_xlabel("test ξ (unified camera model)")
        ax.set_ylabel(ylabel)
        ax.set_xlim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.set_title(f"{key} vs ξ (shaded: training band)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / fname
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def _in_band_reference(result: EvalResult) -> dict | None:
    """The ξ row nearest the centre of the run's training band, if one inside the band was evaluated."""
    if result.get("xi_range") is None:
        return None
    lo, hi = result["xi_range"]
    inside = [r for r in result["rows"] if lo - 1e-9 <= r["xi"] <= hi + 1e-9]
    return min(inside, key=lambda r: abs(r["xi"] - (lo + hi) / 2)) if inside else None


def plot_lens_metrics(results: Sequence[EvalResult], out_dir: str | os.PathLike) -> pathlib.Path:
    """lens_delta1.png: δ1 per lens (one point per run and lens; an open one: median-scaled), each run's in-band ξ
    result as a dashed line in its colour, the image-blind floors (and the scale-aware per-image median constant) as
    grey markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    labels = list(dict.fromkeys(r["label"] for res in results for r in res.get("lenses", [])))
    fig, ax = plt.subplots(figsize=(max(6.4, 1.1 * len(labels) + 2.5), 4.2), dpi=120)
    width = 0.6 / max(len(results), 1)
    for i, res in enumerate(results):
        color = f"C{i}"
        by_label = {r["label"]: r for r in res.get("lenses", [])}
        xs = [j + (i - (len(results) - 1) / 2) * width for j, name in enumerate(labels) if name in by_label]
        ys = [by_label[name]["delta1"] for name in labels if name in by_label]
        ax.plot(xs, ys, "o", color=color, ms=6, label=f"{res['label']} (step {res['step']})")
        ys = [by_label[name].get("delta1_med", _NAN) for name in labels if name in by_label]
        text = "open: the same median-scaled" if i == 0 else None  # one legend entry for all runs
        ax.plot(xs, ys, "o", color=color, mfc="none", ms=6, label=text)
        ref = _in_band_reference(res)
        if ref is not None:
            ax.axhline(
                ref["delta1"], color=color, ls="--", lw=1.2, label=f"ξ = {ref['xi']:g} (in band): {ref['delta1']:.3f}"
            )
    floors = {r["label"]: r for res in results for r in res.get("lenses", []) if "constant_delta1" in r}
    for name, marker, text in (
        ("constant_delta1", "v", "best constant"),
        ("per_pixel_mean_delta1", "x", "mean map"),
        ("per_image_median_delta1", "+", "per-image median constant (scale-aware)"),
    ):
        pts = [(j, floors[n][name]) for j, n in enumerate(labels) if name in floors.get(n, {})]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker, color="0.35", ms=6, ls="none", label=f"image-blind floor: {text}")
    ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_ylabel("δ1 (higher is better)")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("δ1 per test lens (dashed: the in-band ξ result)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "lens_delta1.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def scene_options(run, data: str | None, scenes: str | None) -> dict[str, Any]:
    """The run's data options, with the built-in scenes' style replaced by `scenes` (ValueError where that does not
    apply: a run trained on a folder, or --data given)."""
    if scenes is None:
        return dict(run.data_options)
    from darswin_jax.data.procedural import SCENE_STYLES

    if scenes not in SCENE_STYLES:
        raise ValueError(f"unknown scene style {scenes!r}: choose one of {', '.join(SCENE_STYLES)}")
    if data is not None or run.data is not None:
        raise ValueError("--scenes picks a style of the built-in scenes; it does not apply with a panorama folder")
    return {**run.data_options, "style": scenes}


def eval_folder(workdir: str | os.PathLike, scenes: str | None = None, level: bool = False) -> pathlib.Path:
    """<workdir>/eval, or <workdir>/eval-<style> for the scores on another style of built-in scenes; with `level`
    (the images levelled by their camera's tilt) -levelled appended."""
    name = "eval" if scenes is None else f"eval-{scenes}"
    return pathlib.Path(workdir) / (f"{name}-levelled" if level else name)


def _scene_tilts(source):
    """indices (N,) → (N, 2) the recorded camera pitch and roll of those built-in scenes (ValueError where the
    source records none: a panorama folder or the classic scenes)."""
    factors = getattr(source, "factors", None)
    if factors is None or getattr(source, "style", "classic") == "classic":
        raise ValueError(
            "--level levels each test image by its scene's recorded camera tilt: only the built-in randomised scenes "
            "record one (--scenes random, heldout, ...)"
        )

    def tilts(indices) -> np.ndarray:
        rows = [factors(int(i)) for i in indices]
        return np.array([[f["pitch_deg"], f["roll_deg"]] for f in rows], np.float64)

    return tilts


def evaluate_runs(
    workdirs: Sequence[str | os.PathLike | None],
    xis: Sequence[float] = TEST_XIS,
    *,
    out_dir: str | os.PathLike | None = None,
    labels: Sequence[str] | None = None,
    **options: Any,
) -> dict[str, Any]:
    """Evaluate each run, write its metrics in <workdir>/eval/, and the plots in `out_dir` (default: the single
    run's eval/ folder; required when comparing several runs). → {"results": [...], "plots": [...]}.

    A run's eval/ files keep the scores of the ξ values and lenses not evaluated this time when they were made from
    the same checkpoint step with the same options (`_keep_previous`); the results and plots are this evaluation's."""
    from darswin_jax._writable import check_writable
    from darswin_jax.data.common import cache_dir

    workdirs = list(workdirs) or [None]
    if labels is not None and len(labels) != len(workdirs):
        raise ValueError(f"{len(labels)} labels for {len(workdirs)} workdirs")
    # Every folder this writes, before any run is evaluated: the test sets' cache, each run's eval/, the plots'.
    check_writable(cache_dir(), "DARSWIN_CACHE")
    scenes, level = options.get("scenes"), bool(options.get("level"))
    for wd in workdirs:
        check_writable(eval_folder(resolve_workdir(wd), scenes, level), "the run's eval folder")
    if out_dir is not None:
        check_writable(out_dir, "--out")
    elif len(workdirs) > 1:
        check_writable("runs/compare", "the plots' folder (--out)")
    results, written, curves = [], [], []
    for i, wd in enumerate(workdirs):
        res = evaluate_run(wd, xis, label=labels[i] if labels else None, **options)
        own = eval_folder(res["workdir"], scenes, level)
        kept = _keep_previous(res, own)
        written.extend(write_metrics(kept, own))
        if kept.get("lenses"):
            written.append(own / "lens_metrics.csv")
        if res.get("lens_auto"):
            written.append(own / "lens_auto.csv")
        curve = plot_training_curve(res["workdir"], own / "curve.png", floor_delta1=_in_band_floor(res))
        curves += [] if curve is None else [curve]
        results.append(res)
    if out_dir is None:
        out_dir = (
            eval_folder(results[0]["workdir"], scenes, level) if len(results) == 1 else pathlib.Path("runs/compare")
        )
    if len(results) > 1:
        combined = pathlib.Path(out_dir)
        combined.mkdir(parents=True, exist_ok=True)
        (combined / "metrics.json").write_text(json.dumps([dict(r) for r in results], indent=2) + "\n")
    if any("cameras" in r for r in results):
        plots = curves + [plot_camera_metrics(results, out_dir)]
    else:
        plots = curves + plot_metrics(results, out_dir)
    if any(r.get("lenses") for r in results):
        plots.append(plot_lens_metrics(results, out_dir))
    if any(r.get("lens_auto") for r in results):
        from darswin_jax.train.lens_estimation import plot_estimated_lens

        plots.append(plot_estimated_lens(results, out_dir))
    return {"results": results, "metrics_files": written, "plots": plots}
