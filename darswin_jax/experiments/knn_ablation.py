"""How well the k-NN unprojection rebuilds a depth map from its polar samples (the paper's table 1): pure geometry.

    python -m darswin_jax.experiments.knn_ablation --out docs/results/knn_ablation

Each test depth map (the built-in procedural scenes' test split at ξ = 0.25, `data.test_set`) is sampled on the
polar grid (`sampling.sample_polar`: bilinear, align-corners, zero outside the image) with 4x4, 8x4, 16x4 or 25x4
samples per patch (16 x 64 patches, so 64 to 400 rings of 256 azimuths), then put back on the pixels by the
k-NN unprojection (`knn.knn_table` with k = 4 and `knn.unproject`, the mean of the 4 nearest samples), as the
model's decoder places its features. The error is taken over the valid pixels of each map and averaged over the
maps (the centre, r < S/4, and the middle band, S/4 <= r < 7S/16, also apart). The paper gives its MAE "in %"
without saying what it is relative to, so three normalisations are reported:

- `mae_pct_of_mean`: mean |reconstruction − truth| / mean truth over the map's valid pixels (the primary figure:
  an MAE in units of the map's own depth scale);
- `rel_err_pct`: mean of |reconstruction − truth| / truth over the valid pixels (AbsRel of the reconstruction);
- `mae_pct_of_max`: MAE / the maximum depth 8 m (the MAE of depths normalised to [0, 1]).

Times are medians over repeats of the jitted computation for one image on this machine's CPU: sampling and
unprojection with the table given ("sample + unproject", the work per image when the lens is known), and with
the k-NN table computed too ("with table").

The model takes the same setting as `ModelConfig.patch_kernel` / `patch_kernel2` (`SETTINGS`), so the ablation
can also be trained (`train.py --set patch_kernel=4,2 --set patch_kernel2=2,2` is 8x4).
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import knn, sampling
from darswin_jax.data.common import MAX_DEPTH
from darswin_jax.experiments import write_csv

__all__ = ["PAPER", "SETTINGS", "reconstruct", "reconstruction_errors", "run_ablation"]

# name → (patch_kernel, patch_kernel2) of the model: samples per patch are their products per axis.
SETTINGS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "4x4": ((2, 2), (2, 2)),
    "8x4": ((4, 2), (2, 2)),
    "16x4": ((4, 2), (4, 2)),
    "25x4": ((5, 2), (5, 2)),  # the published model
}
# The paper's table 1 (MAE %, Matterport3D at ξ = 0.25) and the two times its text gives (ms per image, their GPU).
PAPER: dict[str, tuple[float, float | None]] = {"4x4": (4.09, 3.1), "8x4": (2.36, None), "16x4": (1.28, None),
                                                "25x4": (0.8, 10.3)}  # fmt: skip
XI = 0.25  # the paper's ξ for this ablation


def _samples_per_patch(name: str) -> tuple[int, int]:
    (r1, a1), (r2, a2) = SETTINGS[name]
    return (r1 * r2, a1 * a2)


@functools.partial(jax.jit, static_argnames=("samples_per_patch", "radius_cuts", "azimuth_cuts"))
def reconstruct(depth, xi, table=None, *, samples_per_patch=(25, 4), radius_cuts=16, azimuth_cuts=64):
    """One depth map (S, S) sampled on the polar grid of lens ξ and put back on its pixels by the k-NN mean:
    → (S, S). `table` (S², 4) is the lens' `knn.knn_table` (computed here when None)."""
    size = depth.shape[-1]
    opts = dict(samples_per_patch=samples_per_patch, radius_cuts=radius_cuts, azimuth_cuts=azimuth_cuts)
    polar = sampling.sample_polar(depth[..., None], xi, impl="xla", **opts)  # (rings, azimuths, 1)
    if table is None:
        table = knn.knn_table(xi, k=4, image_size=size, **opts)
    return knn.unproject(polar.reshape(-1, 1), table).reshape(size, size)


def reconstruction_errors(rec: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """The three normalisations of the module docstring (in %) and the MAE in m, averaged over maps (N, S, S)."""
    out: dict[str, list[float]] = {"mae_m": [], "mae_pct_of_mean": [], "rel_err_pct": [], "mae_pct_of_max": []}
    for r, d, m in zip(rec, depth, mask & (depth > 0), strict=True):
        if not m.any():
            continue
        err = np.abs(r[m] - d[m]).astype(np.float64)
        out["mae_m"].append(err.mean())
        out["mae_pct_of_mean"].append(100 * err.mean() / d[m].mean())
        out["rel_err_pct"].append(100 * (err / d[m]).mean())
        out["mae_pct_of_max"].append(100 * err.mean() / MAX_DEPTH)
    return {k: float(np.mean(v)) for k, v in out.items()}


def _median_ms(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))


def run_ablation(test: dict[str, np.ndarray], *, settings=tuple(SETTINGS), repeats: int = 20) -> list[dict]:
    """One row per setting: errors over the maps of a fixed-ξ test set (`data.test_set`) and times per image."""
    depth, mask = np.asarray(test["depth"], np.float32), np.asarray(test["mask"], bool)
    xi = float(test["xi"][0])
    size = depth.shape[-1]
    rows = []
    for name in settings:
        spp = _samples_per_patch(name)
        table = knn.knn_table(xi, k=4, image_size=size, samples_per_patch=spp)
        rec = np.stack([np.asarray(reconstruct(jnp.asarray(d), xi, table, samples_per_patch=spp)) for d in depth])
        one = jnp.asarray(depth[0])
        xi32 = jnp.float32(xi)
        row = {"samples_per_patch": name, "rings": 16 * spp[0], "azimuths": 64 * spp[1], "xi": xi,
               "images": len(depth), **reconstruction_errors(rec, depth, mask)}  # fmt: skip
        # Where the error lives: the inner half of the radius and the band out to 7/8 of it, and how often a
        # pixel's 4 nearest samples all lie on one azimuth (crowded rings) instead of around it.
        radius = np.hypot(*np.meshgrid(np.arange(size) - (size - 1) / 2, np.arange(size) - (size - 1) / 2))
        for band, sel in (("centre", radius < size / 4), ("middle", (radius >= size / 4) & (radius < size * 7 / 16))):
            row[f"mae_pct_of_mean_{band}"] = reconstruction_errors(rec, depth, mask & sel[None])["mae_pct_of_mean"]
            azimuth = np.asarray(table)[sel.ravel()] % (64 * spp[1])
            row[f"one_azimuth_share_{band}"] = float(np.mean(np.all(azimuth == azimuth[:, :1], axis=1)))
        row["ms_sample_unproject"] = _median_ms(lambda: reconstruct(one, xi32, table, samples_per_patch=spp), repeats)  # noqa: B023
        row["ms_with_table"] = _median_ms(lambda: reconstruct(one, xi32, samples_per_patch=spp), repeats)  # noqa: B023
        paper_mae, paper_ms = PAPER.get(name, (None, None))
        row["paper_mae_pct"], row["paper_ms"] = paper_mae, paper_ms
        rows.append(row)
    return rows


def markdown_table(rows: list[dict], *, device: str) -> str:
    def cell(v, fmt):
        return "-" if v is None else format(v, fmt)

    lines = [
        f"k-NN reconstruction of the test depth maps at ξ = {rows[0]['xi']:g} ({rows[0]['images']} maps; ours on "
        f"{device}, the paper's on its GPU with Matterport3D)",
        "",
        "| samples / patch | grid | MAE % of mean depth | AbsRel % | MAE % of 8 m | MAE (cm) | centre / middle MAE % | "
        "4-NN on one azimuth, centre / middle | ms / image | ms / image with table | paper MAE % | paper ms / image |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['samples_per_patch']} | {r['rings']} x {r['azimuths']} | {r['mae_pct_of_mean']:.2f} | "
            f"{r['rel_err_pct']:.2f} | {r['mae_pct_of_max']:.2f} | {100 * r['mae_m']:.2f} | "
            f"{r['mae_pct_of_mean_centre']:.2f} / {r['mae_pct_of_mean_middle']:.2f} | "
            f"{100 * r['one_azimuth_share_centre']:.0f} % / {100 * r['one_azimuth_share_middle']:.0f} % | "
            f"{r['ms_sample_unproject']:.2f} | {r['ms_with_table']:.2f} | {cell(r['paper_mae_pct'], '.2f')} | "
            f"{cell(r['paper_ms'], '.1f')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m darswin_jax.experiments.knn_ablation", description=__doc__.split("\n")[0]
    )
    p.add_argument(
        "--out", default="docs/results/knn_ablation", help="output folder (default docs/results/knn_ablation)"
    )
    p.add_argument("--xi", type=float, default=XI, help=f"the test set's ξ (default {XI}, the paper's)")
    p.add_argument("--data", default=None, help="panorama folder (default: the built-in procedural scenes)")
    p.add_argument("--num-images", type=int, default=None, help="only the first N test maps")
    p.add_argument("--only", nargs="+", choices=list(SETTINGS), default=None, help="only these settings")
    p.add_argument("--repeats", type=int, default=20, help="timed repeats per setting (default 20)")
    p.add_argument("--render-size", type=int, default=512, help="test fisheyes' render size (default 512)")
    args = p.parse_args(argv)

    from darswin_jax.data import open_source, test_set

    test = test_set(open_source(args.data), args.xi, render_size=args.render_size)
    if args.num_images is not None:
        test = {k: v[: args.num_images] for k, v in test.items()}
    rows = run_ablation(test, settings=args.only or tuple(SETTINGS), repeats=args.repeats)
    out = pathlib.Path(args.out)
    write_csv(out / "knn_ablation.csv", rows)
    device = f"{jax.devices()[0].platform.upper()} ({jax.devices()[0].device_kind})"
    table = markdown_table(rows, device=device)
    (out / "knn_ablation.md").write_text(table)
    print(table)
    print(f"wrote {out / 'knn_ablation.csv'} and {out / 'knn_ablation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
