"""The lens read off the image: a trained lens estimator (`train.py --task lens`) applied to photos and test sets.

The estimator predicts the equivalent unified ξ of the image's lens (`lens_fit.equivalent_xi`); the depth model then
reads the image through `lens.UnifiedLens(ξ)`. `predict.py --lens auto` and `evaluate.py --lens auto` use it
(docs/lenses.md#without-a-calibration-the-lens-estimator).
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np

from darswin_jax import lens, lens_text
from darswin_jax.rundir import RUNS_DIR, load_run_config

__all__ = [
    "AUTO_COLUMNS",
    "LATEST_LENS",
    "LensEstimate",
    "auto_test_lenses",
    "estimate_batches",
    "estimate_lens",
    "load_estimator",
    "plot_estimated_lens",
    "predict_lens",
    "resolve_lens_run",
    "ring_error_px",
    "score_estimated_lens",
    "write_lens_json",
]

# runs/latest-lens: the last lens-estimator run train.py --task lens finished (runs/latest stays a depth run).
LATEST_LENS = "latest-lens"


def predict_lens(predictor, image: np.ndarray) -> np.ndarray:
    """The estimated equivalent unified ξ (B,) float64 of normalised images (B, S, S, 3); no lens goes in."""
    image = np.asarray(image, np.float32)
    return np.asarray(predictor.predict(image, np.zeros(len(image), np.float32)), np.float64)


def estimate_batches(predictor, batches: list[dict[str, np.ndarray]], *, fov_deg: float,
                     size: int = 64) -> dict[str, float]:  # fmt: skip
    """The estimator's mean absolute error (eval mode) over `batches` whose xi is the true equivalent ξ: of ξ
    ("xi_mae"), and of the image radius over the FOV in pixels of a `size`-px model input ("radius_px",
    `lens_fit.radius_error_px`)."""
    from darswin_jax.lens_fit import unified_normalised

    true = np.concatenate([np.asarray(b["xi"], np.float64) for b in batches])
    pred = np.concatenate([predict_lens(predictor, b["image"]) for b in batches])
    px = np.abs(unified_normalised(pred, fov_deg) - unified_normalised(true, fov_deg)).mean(axis=-1) * size / 2
    return {"xi_mae": float(np.mean(np.abs(pred - true))), "radius_px": float(px.mean())}


def ring_error_px(xi_hat: np.ndarray, true_lens: lens.RadialLens, *, fov_deg: float, size: int = 64) -> np.ndarray:
    """Per estimate: the mean |ρ(θ; ξ̂) − ρ_true(θ)| over the comparison angles, in pixels of a `size`-px input."""
    from darswin_jax.lens_fit import normalised_radius, unified_normalised

    rho = unified_normalised(np.asarray(xi_hat, np.float64), fov_deg)
    return np.abs(rho - normalised_radius(true_lens, fov_deg)).mean(axis=-1) * size / 2


def resolve_lens_run(workdir: str | os.PathLike | None) -> pathlib.Path:
    """The lens-estimator run folder given, or runs/latest-lens; FileNotFoundError / ValueError naming the problem."""
    from darswin_jax.models.io import model_task

    if workdir is None:
        path = RUNS_DIR / LATEST_LENS
        if not path.exists():
            raise FileNotFoundError(
                f"no lens estimator: {path} does not exist (train one with python train.py --task lens, or pass "
                "--lens-model RUN; or give the photo's lens with --xi or --calib)"
            )
        path = path.resolve()
    else:
        path = pathlib.Path(workdir)
        if not (path / "run.json").is_file():
            raise FileNotFoundError(f"--lens-model {path}: no run.json there (not a training run)")
    run = load_run_config(path)
    if model_task(run.model) != "lens":
        raise ValueError(f"--lens-model {path} is a {run.model} run, not a lens estimator (train.py --task lens)")
    return path


class LensEstimate(dict):
    """{"family": "unified", "xi", "fov_deg", "estimator": run folder, "step"}: one image's estimated lens."""


def load_estimator(workdir: str | os.PathLike | None = None, *, step: int | None = None):
    """(predictor, config, run folder, step) of a lens-estimator run (default runs/latest-lens)."""
    import jax

    from darswin_jax.models.io import load_run
    from darswin_jax.train.inference import Predictor, data_mesh

    path = resolve_lens_run(workdir)
    model, config, run, ck_step = load_run(path, step=step, fallback=step is None)
    return Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices())), config, path, ck_step


def estimate_lens(view: np.ndarray, estimator=None) -> LensEstimate:
    """The lens of a fisheye seen as the estimator reads it: `view` (S, S, 3) RGB in [0, 1], its 175° circle
    inscribed (`predict.prepare_photo` at the estimator's `image_size`). `estimator`: `load_estimator`'s result
    (default: runs/latest-lens)."""
    from darswin_jax import data

    predictor, config, path, step = estimator if estimator is not None else load_estimator()
    if view.shape != (config.image_size, config.image_size, 3):
        size = config.image_size
        raise ValueError(f"estimate_lens: the view must be ({size}, {size}, 3), got {view.shape}")
    xi = float(predict_lens(predictor, data.normalize_rgb(view)[None])[0])
    return LensEstimate(family="unified", xi=xi, fov_deg=float(config.fov_deg), estimator=str(path), step=int(step))


def write_lens_json(estimate: dict[str, Any], path: pathlib.Path) -> pathlib.Path:
    """`<output>_lens.json`: the lens family and its parameters (and where they came from), atomically."""
    from darswin_jax._atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(dict(estimate), indent=1) + "\n")
    return path


# evaluate.py --lens auto: lens_auto.csv, one row per test set (a ξ set or a lens set).
AUTO_COLUMNS = ("set", "lens", "xi_true", "xi_est_mean", "xi_est_std", "xi_mae", "radius_px", "delta1",
                "delta1_auto", "abs_rel", "abs_rel_auto", "delta1_med", "delta1_med_auto", "n_images")  # fmt: skip


def auto_test_lenses() -> list[tuple[str, lens.RadialLens]]:
    """The lens sets `evaluate.py --lens auto` scores beside the ξ sets (when no --lens is given): the unified lens
    beyond ξ = 1 (1.5, 2, 2.5, 3), the equidistant and equisolid lenses, the published Kannala-Brandt calibrations
    (`fisheye_synth.KB_CALIBRATIONS`) and the radial lenses of KITTI-360 image_02 (MEI) and WoodScape FV."""
    from darswin_jax.data.fisheye_synth import KB_CALIBRATIONS, builtin_camera

    out = [(f"unified:{x:g}", lens.UnifiedLens(x)) for x in (1.5, 2.0, 2.5, 3.0)]
    out += [("equidistant", lens.Equidistant()), ("equisolid", lens.Equisolid())]
    out += [(name, lens_text.lens_from_spec(spec)) for name, spec in KB_CALIBRATIONS.items()]
    out += [(name, builtin_camera(name)[0].lens) for name in ("kitti360-02", "woodscape-fv")]
    return out


def score_estimated_lens(
    predictor,
    estimator,
    source,
    render: dict[str, Any],
    sets,
    *,
    calibrated: dict[str, dict],
    batch_size: int = 8,
    num_images: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Depth scored with each image's estimated lens beside the calibrated scores: one AUTO_COLUMNS row per test
    set. `sets`: (label, ξ or lens) pairs rendered as `data.test_set` does with `render`; `calibrated`: label → the
    set's metrics with its true lens (evaluate.py's rows); `estimator`: `load_estimator`'s result."""
    from darswin_jax import data
    from darswin_jax._progress import Progress
    from darswin_jax.lens_fit import equivalent_xi
    from darswin_jax.train.inference import evaluate_test_set

    est_predictor, config, _, _ = estimator
    size, fov = render.get("size", 64), render.get("fov_deg", lens.DEFAULT_FOV_DEG)
    rows = []
    bar = Progress(len(sets), desc="evaluate with the estimated lens", unit="set", disable=not progress)
    for label, curve in sets:
        test = data.test_set(source, curve, **render)
        n = len(test["image"]) if num_images is None else min(num_images, len(test["image"]))
        est_render = {**render, "size": config.image_size, "fov_deg": config.fov_deg}
        seen = test if est_render == render else data.test_set(source, curve, **est_render)
        xi_hat = predict_lens(est_predictor, seen["image"][:n])
        true_lens = lens.as_lens(curve)
        xi_true = float(equivalent_xi(true_lens, fov))
        px = ring_error_px(xi_hat, true_lens, fov_deg=fov, size=size)
        sliced = {k: np.asarray(test[k][:n]) for k in ("image", "depth", "mask")}
        auto = evaluate_test_set(predictor, {**sliced, "xi": xi_hat.astype(np.float32)}, batch_size=batch_size)
        cal = calibrated[label]
        rows.append({
            "set": label, "lens": lens_text.lens_spec(true_lens),
            "xi_true": xi_true, "xi_est_mean": float(xi_hat.mean()), "xi_est_std": float(xi_hat.std()),
            "xi_mae": float(np.abs(xi_hat - xi_true).mean()), "radius_px": float(px.mean()),
            "delta1": cal["delta1"], "delta1_auto": auto["delta1"], "abs_rel": cal["abs_rel"],
            "abs_rel_auto": auto["abs_rel"], "delta1_med": cal.get("delta1_med"), "delta1_med_auto": auto["delta1_med"],
            "n_images": n,
        })  # fmt: skip
        bar.update(1, set=label, xi_mae=round(rows[-1]["xi_mae"], 3))
    bar.close()
    return rows


def plot_estimated_lens(results, out_dir) -> pathlib.Path:
    """lens_auto.png: per test set, δ1 with the true lens (filled) and with the estimated one (open), and the
    estimated ξ against the true equivalent ξ (the diagonal: a perfect estimator), for every run scored."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12.0, 4.4), dpi=120, gridspec_kw={"width_ratios": [2.2, 1]})
    for i, res in enumerate(results):
        rows = res.get("lens_auto") or []
        xs = np.arange(len(rows))
        ax.plot(xs, [r["delta1"] for r in rows], "o", color=f"C{i}", label=f"{res['label']}: true lens")
        ax.plot(xs, [r["delta1_auto"] for r in rows], "o", mfc="none", color=f"C{i}", ms=9, label="estimated lens")
        ax.set_xticks(xs, [r["set"] for r in rows], rotation=60, ha="right", fontsize=7)
        bx.errorbar([r["xi_true"] for r in rows], [r["xi_est_mean"] for r in rows],
                    yerr=[r["xi_est_std"] for r in rows], fmt="o", color=f"C{i}", ms=4, capsize=2)  # fmt: skip
    top = max([3.0] + [r["xi_true"] for res in results for r in res.get("lens_auto") or []])
    bx.plot([0, top], [0, top], color="0.5", lw=1)
    ax.set_ylabel("δ1 (higher is better)")
    ax.set_title("depth with the true lens and with the estimated one")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    bx.set_xlabel("true equivalent ξ")
    bx.set_ylabel("estimated ξ (mean ± sd over images)")
    bx.set_title("the lens estimator")
    bx.grid(alpha=0.3)
    fig.tight_layout()
    path = out / "lens_auto.png"
    fig.savefig(path)
    plt.close(fig)
    return path
