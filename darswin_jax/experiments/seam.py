"""A trained model's error next to the azimuth seam φ = 0 against the whole image (the circular-window ablation).

    python -m darswin_jax.experiments.seam --workdir runs/exp2/d9_circ --xi 0.3 0.6 1.0 --deg 5

The polar token grid starts and ends at φ = 0 (the ray pointing down the image, `sampling.azimuths`): the
published shifted windows mask attention across it, so pixels there never mix features from both sides, unlike
every other azimuth. For each test ξ this pools the test set's valid pixels of three regions and reports δ1 and
AbsRel over each: every pixel ("all"), the pixels whose azimuth is within ±deg of φ = 0 ("seam"), and, as a
control of the same shape where no seam is, within ±deg of φ = 180° ("opposite"). Writes
<workdir>/eval/seam.csv (or --out). Metrics are pooled over pixels (a band of a few degrees holds too few pixels
per image for per-image scores).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import numpy as np

from darswin_jax.experiments import write_csv

__all__ = ["pixel_azimuth_deg", "seam_metrics"]

REGIONS = ("all", "seam", "opposite")


def pixel_azimuth_deg(size: int = 64) -> np.ndarray:
    """(size, size) azimuth φ of each pixel centre in degrees in (−180, 180]: 0 down the image (+row), 90 to the
    right (+col), the convention of the polar grid (`sampling.azimuths`)."""
    c = (size - 1) / 2
    rows, cols = np.meshgrid(np.arange(size) - c, np.arange(size) - c, indexing="ij")
    return np.degrees(np.arctan2(cols, rows))


def seam_metrics(pred: np.ndarray, depth: np.ndarray, mask: np.ndarray, *, deg: float = 5.0) -> list[dict]:
    """Pooled δ1 and AbsRel over the valid pixels of each region (pred, depth, mask (N, S, S))."""
    phi = pixel_azimuth_deg(depth.shape[-1])
    regions = {
        "all": np.ones_like(phi, bool),
        "seam": np.abs(phi) <= deg,
        "opposite": 180.0 - np.abs(phi) <= deg,
    }
    valid = mask & (depth > 0)
    rows = []
    for name in REGIONS:
        sel = valid & regions[name][None]
        p, t = pred[sel].astype(np.float64), depth[sel].astype(np.float64)
        n = int(sel.sum())
        ratio = np.maximum(p / t, t / p) if n else np.array([np.nan])
        rows.append(
            {
                "region": name,
                "deg": float(deg),
                "pixels": n,
                "delta1": float(np.mean(ratio < 1.25)) if n else float("nan"),
                "abs_rel": float(np.mean(np.abs(p - t) / t)) if n else float("nan"),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m darswin_jax.experiments.seam", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default=None, help="run folder (default runs/latest)")
    p.add_argument("--xi", nargs="+", type=float, default=[0.6], help="test ξ values (default 0.6)")
    p.add_argument("--deg", type=float, default=5.0, help="half-width of the seam band in degrees (default 5)")
    p.add_argument("--num-images", type=int, default=None, help="only the first N test images")
    p.add_argument("--render-size", type=int, default=None, help="test fisheyes' render size (default 512)")
    p.add_argument("--out", default=None, help="CSV to write (default <workdir>/eval/seam.csv)")
    args = p.parse_args(argv)
    if not 0 < args.deg < 180:
        p.error(f"--deg must lie in (0, 180), got {args.deg}")

    from darswin_jax.data import open_source, test_set
    from darswin_jax.models.io import load_run
    from darswin_jax.rundir import resolve_workdir
    from darswin_jax.train.evaluate import benchmark_render_options
    from darswin_jax.train.inference import Predictor, data_mesh

    path = resolve_workdir(args.workdir)
    model, config, run, step = load_run(path)
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    source = open_source(run.data, **run.data_options)
    render = benchmark_render_options(run, args.render_size)
    rows = []
    for xi in args.xi:
        test = test_set(source, xi, **render)
        n = len(test["image"]) if args.num_images is None else args.num_images
        pred = predictor.predict(test["image"][:n], test["xi"][:n])
        for r in seam_metrics(pred, test["depth"][:n], test["mask"][:n].astype(bool), deg=args.deg):
            rows.append({"xi": xi, "circular_azimuth": config.circular_azimuth, **r})
            print(
                f"xi {xi:.2f}  {r['region']:<8} (±{args.deg:g}°)  pixels {r['pixels']:7d}  delta1 {r['delta1']:.4f}  "
                f"abs_rel {r['abs_rel']:.4f}",
                flush=True,
            )
    out = pathlib.Path(args.out) if args.out else path / "eval" / "seam.csv"
    write_csv(out, rows)
    print(f"wrote {out} (step {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
