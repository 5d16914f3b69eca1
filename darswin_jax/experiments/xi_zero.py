"""Where a trained model's error lives across lenses: δ1 per band of incidence angle θ, at each test ξ.

    python -m darswin_jax.experiments.xi_zero --workdir runs/latest --xi 0 0.3 0.6 1.0 --out docs/results/xi_zero.csv

For every test pixel the lens gives its incidence angle θ (its ray's angle to the optical axis); pixels are pooled
per θ band over the test set. For each (ξ, band) it reports the share of the valid pixels the band holds, the
pooled δ1, and the median of prediction / target. If a model's δ1 at a given θ is the same under every lens, a
change of the per-image score with ξ comes from how the lens spreads the pixels over θ (a property of the lens and
the scenes, not a defect); a δ1 that differs at equal θ points at what the lens does to the picture. The last
column measures that: the mean change of the polar samples from one ring to the next in the band (the rings sit at
fixed θ, so a lens that spreads a band over more pixels shows the model more detail there).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import lens, sampling
from darswin_jax.data import open_source, test_set
from darswin_jax.models.io import load_run
from darswin_jax.rundir import resolve_workdir
from darswin_jax.train.evaluate import benchmark_render_options
from darswin_jax.train.inference import Predictor, data_mesh

__all__ = ["THETA_BANDS_DEG", "pixel_theta", "theta_band_metrics"]

THETA_BANDS_DEG = (0.0, 30.0, 60.0, 75.0, 82.0, 85.0, 87.5)


def pixel_theta(xi: float, size: int = 64, fov_deg: float = lens.DEFAULT_FOV_DEG) -> np.ndarray:
    """(size, size) incidence angle of each pixel centre in degrees (NaN outside the FOV circle), the data's
    convention: centres on linspace(−1, 1, size), the FOV circle at radius 1."""
    u = np.linspace(-1.0, 1.0, size)
    r = np.hypot(u[None, :], u[:, None])
    focal = float(lens.focal_for_fov(xi, fov_deg, width=2.0))  # the circle r = 1 is the FOV edge
    theta = np.degrees(lens.unified_angle_np(r, float(xi), focal))
    return np.where(r <= 1.0, theta, np.nan)


def theta_band_metrics(pred: np.ndarray, depth: np.ndarray, mask: np.ndarray, theta: np.ndarray) -> list[dict]:
    """Per θ band: share of valid pixels, pooled δ1 and median pred / target (pred, depth, mask (N, S, S))."""
    valid = mask & (depth > 0) & np.isfinite(theta)[None]
    total = valid.sum()
    rows = []
    for lo, hi in zip(THETA_BANDS_DEG[:-1], THETA_BANDS_DEG[1:], strict=True):
        sel = valid & ((theta >= lo) & (theta < hi))[None]
        n = int(sel.sum())
        p, t = pred[sel], depth[sel]
        ratio = p / t if n else np.array([np.nan])
        rows.append(
            {
                "theta_lo": lo,
                "theta_hi": hi,
                "pixel_share": n / max(int(total), 1),
                "delta1": float(np.mean(np.maximum(ratio, 1 / ratio) < 1.25)) if n else float("nan"),
                "median_ratio": float(np.median(ratio)) if n else float("nan"),
                "pixels": n,
            }
        )
    return rows


def ring_roughness(images: np.ndarray, xi: float, **grid_options) -> tuple[np.ndarray, np.ndarray]:
    """How much the polar samples change from one ring to the next: (ring θ in degrees (R − 1,), mean |Δ| over
    images, azimuths and channels (R − 1,)). Rings are fixed in θ, so at equal θ this compares how sharp the
    same part of the view looks to the model under different lenses."""
    polar = jax.vmap(lambda im: sampling.sample_polar(im, xi, impl="xla", **grid_options))(jnp.asarray(images))
    diff = jnp.mean(jnp.abs(jnp.diff(polar, axis=1)), axis=(0, 2, 3))
    theta = np.degrees(np.asarray(sampling.ring_angles(grid_options.get("spacing", "g"))))
    return (theta[1:] + theta[:-1]) / 2, np.asarray(diff)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m darswin_jax.experiments.xi_zero", description=__doc__.split("\n")[0])
    p.add_argument("--workdir", default=None, help="run folder (default runs/latest)")
    p.add_argument("--xi", nargs="+", type=float, default=[0.0, 0.3, 0.6, 1.0])
    p.add_argument("--out", default=None, help="CSV to write (default <workdir>/eval/theta_bands.csv)")
    args = p.parse_args(argv)
    path = resolve_workdir(args.workdir)
    model, config, run, step = load_run(path)
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    source = open_source(run.data, **run.data_options)
    render = benchmark_render_options(run)
    rows = []
    for xi in args.xi:
        test = test_set(source, xi, **render)
        pred = np.concatenate(
            [predictor.predict(test["image"][i : i + 8], test["xi"][i : i + 8]) for i in range(0, len(test["xi"]), 8)]
        )
        theta = pixel_theta(xi, size=pred.shape[-1], fov_deg=config.fov_deg)
        ring_theta, rough = ring_roughness(test["image"], xi, **config.grid_options())
        for r in theta_band_metrics(pred, test["depth"], test["mask"].astype(bool), theta):
            band = (ring_theta >= r["theta_lo"]) & (ring_theta < r["theta_hi"])
            r["sample_roughness"] = float(rough[band].mean()) if band.any() else float("nan")
            rows.append({"xi": xi, **r})
            print(
                f"xi {xi:.2f}  theta {r['theta_lo']:4.1f}-{r['theta_hi']:4.1f}  share {r['pixel_share']:.3f}  "
                f"delta1 {r['delta1']:.3f}  median pred/target {r['median_ratio']:.3f}  "
                f"ring-to-ring |Δ| {r['sample_roughness']:.4f}",
                flush=True,
            )
    out = pathlib.Path(args.out) if args.out else path / "eval" / "theta_bands.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {out} (step {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
