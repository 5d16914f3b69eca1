"""What a wrong lens costs: depth scores when a model is told lens ξ' for images taken through ξ.

    python -m darswin_jax.experiments.wrong_lens --workdir runs/default --workdir runs/cnn --out docs/results/wrong_lens

For each run and each pair (ξ, ξ') of the grid, the ξ test set (`data.test_set`: the run's test panoramas through
the unified lens ξ, yaw 0) is predicted with ξ' given to the model as the lens, and scored with the usual metrics
(docs/reference.md#evaluation), the median-scaled δ1 too. ξ' = ξ is the calibrated score. A model that never sees the
lens (the CNN U-Net and the other Cartesian baselines) gives the same score for every ξ': its row is the reference.
ξ values beyond 1 (`--beyond`) are lenses of the real fisheye cameras' kind (KITTI-360's MEI ξ is 2.2-2.6): the
model gets them as ξ' only (the test images stay in [0, 1]) unless `--true-beyond` renders them too.

Writes wrong_lens.csv (label, model, xi_true, xi_given, error = ξ' − ξ, delta1, abs_rel, delta1_med, n_images),
heatmap_<label>.png (δ1 over ξ and ξ') and delta1_vs_error.png (δ1 − calibrated δ1 against ξ' − ξ, mean over ξ, per
run), and tolerance.csv: per run, the largest |ξ' − ξ| whose mean δ1 loss stays within 0.01 and 0.05.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from darswin_jax import lens
from darswin_jax._progress import Progress
from darswin_jax.experiments import write_csv

__all__ = ["COLUMNS", "run_wrong_lens", "tolerances"]

COLUMNS = ("label", "model", "xi_true", "xi_given", "error", "delta1", "abs_rel", "delta1_med", "n_images")
GRID = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0)


def run_wrong_lens(
    workdirs: Sequence[str],
    *,
    xis: Sequence[float] = GRID,
    given: Sequence[float] | None = None,
    labels: Sequence[str] | None = None,
    num_images: int | None = None,
    batch_size: int = 8,
    progress: bool = True,
) -> list[dict]:
    """Rows of COLUMNS for every run × true ξ × given ξ' (given: default the true grid)."""
    import jax

    from darswin_jax import data as data_mod
    from darswin_jax.metrics import depth_metrics, mean_metrics
    from darswin_jax.models.io import load_run, require_depth_run
    from darswin_jax.rundir import resolve_workdir
    from darswin_jax.train.evaluate import benchmark_render_options
    from darswin_jax.train.inference import Predictor, data_mesh

    given = list(xis if given is None else given)
    if labels is not None and len(labels) != len(workdirs):
        raise ValueError(f"{len(labels)} labels for {len(workdirs)} workdirs")
    for x in [*xis, *given]:
        if not np.isfinite(x) or x < 0:
            raise ValueError(f"ξ must be a finite number >= 0, got {x}")
    rows = []
    for k, wd in enumerate(workdirs):
        path = resolve_workdir(wd)
        require_depth_run(path)
        model, config, run, _ = load_run(path)
        render = benchmark_render_options(run)
        fov = render.get("fov_deg", lens.DEFAULT_FOV_DEG)
        for x in [*xis, *given]:
            lens.UnifiedLens(float(x)).check(fov)  # a ξ that folds inside the FOV: ValueError naming it
        predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
        source = data_mod.open_source(run.data, **{"progress": progress, **run.data_options})
        label = labels[k] if labels else path.name
        bar = Progress(len(xis) * len(given), desc=f"wrong lens {label}", unit="pair", disable=not progress)
        for xt in xis:
            curve = float(xt) if xt <= 1 else lens.UnifiedLens(float(xt))
            test = data_mod.test_set(source, curve, **render)
            n = len(test["image"]) if num_images is None else min(num_images, len(test["image"]))
            image, depth, mask = (np.asarray(test[key][:n]) for key in ("image", "depth", "mask"))
            for xg in given:
                pred = predictor.predict(image, np.full(n, xg, np.float32))
                m = mean_metrics({k2: np.asarray(v) for k2, v in depth_metrics(pred, depth, mask).items()})
                med = mean_metrics({k2: np.asarray(v) for k2, v in
                                    depth_metrics(pred, depth, mask, scale="median").items()})  # fmt: skip
                rows.append(
                    {
                        "label": label,
                        "model": run.model,
                        "xi_true": float(xt),
                        "xi_given": float(xg),
                        "error": round(float(xg) - float(xt), 6),
                        "delta1": m["delta1"],
                        "abs_rel": m["abs_rel"],
                        "delta1_med": med["delta1"],
                        "n_images": m["n_images"],
                    }
                )
                bar.update(1, xi=xt, given=xg, delta1=round(m["delta1"], 3))
        bar.close()
    return rows


def tolerances(rows: list[dict], losses: Sequence[float] = (0.01, 0.05)) -> list[dict]:
    """Per label: the mean δ1 loss against the calibrated δ1 per lens error, and the largest |ξ' − ξ| of the grid up
    to which every error of that size or less (both signs) loses at most each of `losses`."""
    out = []
    for label in dict.fromkeys(r["label"] for r in rows):
        own = [r for r in rows if r["label"] == label]
        calibrated = {r["xi_true"]: r["delta1"] for r in own if r["error"] == 0}
        loss: dict[float, list[float]] = {}
        for r in own:
            if r["xi_true"] in calibrated:
                loss.setdefault(round(abs(r["error"]), 6), []).append(calibrated[r["xi_true"]] - r["delta1"])
        mean_loss = {e: float(np.mean(v)) for e, v in sorted(loss.items())}
        row = {"label": label}
        for budget in losses:
            ok = 0.0
            for e, v in mean_loss.items():
                if v > budget:
                    break
                ok = e
            row[f"max_error_loss_{budget:g}"] = ok
        out.append(row)
    return out


def plot(rows: list[dict], out: pathlib.Path) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    labels = list(dict.fromkeys(r["label"] for r in rows))
    for label in labels:
        own = [r for r in rows if r["label"] == label]
        xt = sorted({r["xi_true"] for r in own})
        xg = sorted({r["xi_given"] for r in own})
        grid = np.full((len(xt), len(xg)), np.nan)
        for r in own:
            grid[xt.index(r["xi_true"]), xg.index(r["xi_given"])] = r["delta1"]
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0, vmax=1, aspect="auto")
        ax.set_xticks(range(len(xg)), [f"{v:g}" for v in xg])
        ax.set_yticks(range(len(xt)), [f"{v:g}" for v in xt])
        for i in range(len(xt)):
            for j in range(len(xg)):
                ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7, color="w")
        ax.set_xlabel("ξ' given to the model")
        ax.set_ylabel("ξ of the images")
        ax.set_title(f"δ1, {label}")
        fig.colorbar(im, ax=ax)
        fig.tight_layout()
        path = out / f"heatmap_{label}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label in labels:
        own = [r for r in rows if r["label"] == label]
        calibrated = {r["xi_true"]: r["delta1"] for r in own if r["error"] == 0}
        by_err: dict[float, list[float]] = {}
        for r in own:
            if r["xi_true"] in calibrated:
                by_err.setdefault(r["error"], []).append(r["delta1"] - calibrated[r["xi_true"]])
        errs = sorted(by_err)
        ax.plot(errs, [np.mean(by_err[e]) for e in errs], marker="o", label=label)
    ax.axhline(-0.01, color="grey", ls=":", lw=1)
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_xlabel("lens error ξ' − ξ")
    ax.set_ylabel("δ1 − calibrated δ1 (mean over ξ)")
    ax.legend()
    fig.tight_layout()
    path = out / "delta1_vs_error.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [*written, path]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m darswin_jax.experiments.wrong_lens",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--workdir", action="append", required=True, metavar="RUN", help="a trained depth run (repeat)")
    p.add_argument("--label", action="append", default=None, help="one per --workdir (default: the folder names)")
    p.add_argument("--xi", nargs="+", type=float, default=list(GRID), help="true ξ of the test sets (and ξ')")
    p.add_argument("--beyond", nargs="*", type=float, default=[], help="more ξ' given, beyond 1 (e.g. 1.5 2.2)")
    p.add_argument("--true-beyond", action="store_true", help="render test sets at the --beyond ξ too")
    p.add_argument("--num-images", type=int, default=None, help="only the first N test images")
    p.add_argument("--out", required=True)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        given = [*args.xi, *args.beyond]
        xis = [*args.xi, *(args.beyond if args.true_beyond else [])]
        rows = run_wrong_lens(
            args.workdir,
            xis=xis,
            given=given,
            labels=args.label,
            num_images=args.num_images,
            progress=not args.no_progress,
        )
    except (ValueError, FileNotFoundError) as err:
        print(f"wrong_lens: {err}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "wrong_lens.csv", rows)
    tol = tolerances(rows)
    write_csv(out / "tolerance.csv", tol)
    for path in plot(rows, out):
        print(path)
    for t in tol:
        print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
