"""Where a trained model's error lives across lenses: δ1 per band of incidence angle θ, at each test ξ.

    python -m darswin_jax.experiments.xi_zero --workdir runs/latest --xi 0 0.3 0.6 1.0 --out docs/results/xi_zero.csv

For every test pixel the lens gives its incidence angle θ (its ray's angle to the optical axis); pixels are pooled
per θ band over the test set. For each (ξ, band) it reports the share of the valid pixels the band holds, the
pooled δ1, and the median of prediction / target. If a model's δ1 at a given θ is the same under every lens, a
change of the per-image score with ξ comes from how the lens spreads the pixels over θ (a property of the lens and
the scenes, not a defect); a δ1 that differs at equal θ points at what the lens does to the picture. The last
column measures that: the mean change of the polar samples from one ring to the next in the band (the rings sit at
fixed θ, so a lens that spreads a band over more pixels shows the model more detail there).

`--decoder-check XI_REF` separates the encoder from the decoder (`decoder_check`): since the rings sit at fixed θ,
the XI_REF samples of a panorama see the same rays as the ξ samples, so feeding them to the encoder under the ξ
k-NN table changes only what the encoder sees; and the XI_REF prediction warped to the ξ pixels is what a decoder
that only placed features by ray would give.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import lens, sampling
from darswin_jax.data import open_source, test_set
from darswin_jax.experiments import write_csv
from darswin_jax.models.io import load_run
from darswin_jax.rundir import resolve_workdir
from darswin_jax.train.evaluate import benchmark_render_options
from darswin_jax.train.inference import Predictor, data_mesh

__all__ = ["THETA_BANDS_DEG", "decoder_check", "pixel_theta", "theta_band_metrics", "warp_to_lens"]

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


def warp_to_lens(depth: np.ndarray, xi_from: float, xi_to: float, fov_deg: float = lens.DEFAULT_FOV_DEG) -> np.ndarray:
    """Depth maps (N, S, S) of lens ξ_from → the same maps on the pixels of lens ξ_to: each pixel takes the value
    of the ξ_from pixel nearest to where its ray lands (0 outside the FOV). The geometric truth a lens-invariant
    decoder would reach from the ξ_from features."""
    size = depth.shape[-1]
    u = np.linspace(-1.0, 1.0, size)
    x, y = np.meshgrid(u, u)
    theta = np.radians(pixel_theta(xi_to, size=size, fov_deg=fov_deg))
    r_from = lens.unified_radius_np(theta, float(xi_from), float(lens.focal_for_fov(xi_from, fov_deg, width=2.0)))
    phi = np.arctan2(y, x)
    col = np.rint((r_from * np.cos(phi) + 1) / 2 * (size - 1))
    row = np.rint((r_from * np.sin(phi) + 1) / 2 * (size - 1))
    inside = np.isfinite(theta) & (col >= 0) & (col < size) & (row >= 0) & (row < size)
    col, row = np.where(inside, col, 0).astype(int), np.where(inside, row, 0).astype(int)
    return np.where(inside[None], depth[:, row, col], 0.0).astype(depth.dtype)


def _pooled(pred: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Mean per-image δ1 and the median of prediction / target over all valid pixels."""
    valid = mask & (depth > 0) & (pred > 0)
    ratios = [pred[i][valid[i]] / depth[i][valid[i]] for i in range(len(pred))]
    d1 = [np.mean(np.maximum(r, 1 / r) < 1.25) for r in ratios if r.size]
    return float(np.mean(d1)), float(np.median(np.concatenate(ratios)))


def decoder_check(
    model, config, sets: dict[float, dict], preds: dict[float, np.ndarray], xi_ref: float, *, batch: int = 8
) -> list[dict]:
    """Where a lens's error arises, in the encoder's input or in the decoder's layout on the pixels.

    `sets`: {ξ: test set} of the same panoramas, including ξ_ref; `preds`: {ξ: the model's eval-mode prediction on
    that set} (`Predictor.predict`). Per ξ: δ1 and median pred / target of the model on its own images ("own");
    with the encoder fed the ξ_ref samples of the same panoramas and the decoder the ξ k-NN table ("ref_samples":
    the rings sit at fixed θ, so both lenses' samples see the same rays and only the pixel layout is the ξ lens's);
    and of the ξ_ref prediction warped to the ξ pixels ("ref_warped").
    """
    from flax import nnx

    from darswin_jax.models.io import knn_tables

    model.eval()
    opts = config.grid_options()
    sample = jax.jit(jax.vmap(lambda im, x: sampling.sample_polar(im, x, impl="xla", **opts)))
    from_polar = nnx.jit(lambda m, polar, xi, table: m.from_polar(polar, xi, table))
    ref = sets[xi_ref]

    def swapped_pred(xis):
        """The ξ_ref samples of the reference images, decoded with the tables of the lenses `xis`."""
        out = []
        for i in range(0, len(xis), batch):
            xi = jnp.asarray(xis[i : i + batch])
            polar = sample(jnp.asarray(ref["image"][i : i + batch]), jnp.full(xi.shape, xi_ref, jnp.float32))
            out.append(np.asarray(from_polar(model, polar, xi, knn_tables("darswin-unet", config, xi))))
        return np.concatenate(out)

    rows = []
    for xi, test in sets.items():
        if not np.array_equal(test["index"], ref["index"]):
            raise ValueError("decoder_check: every test set must hold the same panoramas as the ξ_ref set")
        mask = test["mask"].astype(bool)
        own = _pooled(preds[xi], test["depth"], mask)
        swapped = _pooled(swapped_pred(test["xi"]), test["depth"], mask)
        warped = _pooled(warp_to_lens(preds[xi_ref], xi_ref, xi, config.fov_deg), test["depth"], mask)
        rows.append(
            {
                "xi": xi, "xi_ref": xi_ref, "own_delta1": own[0], "own_median_ratio": own[1],
                "ref_samples_delta1": swapped[0], "ref_samples_median_ratio": swapped[1],
                "ref_warped_delta1": warped[0], "ref_warped_median_ratio": warped[1],
            }
        )  # fmt: skip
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
    p.add_argument(
        "--decoder-check",
        type=float,
        default=None,
        metavar="XI_REF",
        help="also write <workdir>/eval/decoder_check.csv: each --xi with the encoder fed the XI_REF samples of the "
        "same panoramas, and the XI_REF prediction warped to its pixels (`decoder_check`)",
    )
    args = p.parse_args(argv)
    path = resolve_workdir(args.workdir)
    model, config, run, step = load_run(path)
    if args.decoder_check is not None and not hasattr(model, "from_polar"):
        p.error(f"--decoder-check feeds a DarSwin-Unet encoder other polar samples; {path} is a {run.model} run")
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    source = open_source(run.data, **run.data_options)
    render = benchmark_render_options(run)
    # Every test set and prediction once, for the θ bands and the decoder check alike.
    extra = {args.decoder_check} if args.decoder_check is not None else set()
    sets = {xi: test_set(source, xi, **render) for xi in sorted(set(args.xi) | extra)}
    preds = {xi: predictor.predict(test["image"], test["xi"]) for xi, test in sets.items()}
    rows = []
    for xi in args.xi:
        test, pred = sets[xi], preds[xi]
        theta = pixel_theta(xi, size=pred.shape[-1], fov_deg=config.fov_deg)
        # The roughness column reads the model's polar grid; a baseline has none (no rings: the column is NaN).
        if hasattr(config, "grid_options"):
            ring_theta, rough = ring_roughness(test["image"], xi, **config.grid_options())
        else:
            ring_theta, rough = np.empty(0), np.empty(0)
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
    write_csv(out, rows)
    print(f"wrote {out} (step {step})")
    if args.decoder_check is not None:
        checks = decoder_check(model, config, sets, preds, args.decoder_check)
        for r in checks:
            print(
                f"xi {r['xi']:.2f}  own delta1 {r['own_delta1']:.3f} (median ratio {r['own_median_ratio']:.3f})  "
                f"encoder fed xi={r['xi_ref']:g} samples {r['ref_samples_delta1']:.3f} "
                f"({r['ref_samples_median_ratio']:.3f})  xi={r['xi_ref']:g} prediction warped "
                f"{r['ref_warped_delta1']:.3f} ({r['ref_warped_median_ratio']:.3f})",
                flush=True,
            )
        check_out = out.with_name("decoder_check.csv")
        write_csv(check_out, checks)
        print(f"wrote {check_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
