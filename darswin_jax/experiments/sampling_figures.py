"""Where the three spacings put the samples (the paper's sampling ablation, figs. 3 and 4): pure geometry, seconds.

    python -m darswin_jax.experiments.sampling_figures --out docs/results/sampling

Writes into --out:
- samples.png: the polar sample positions on the 64 px image at ξ = 0 and ξ = 1 for the spacings "g" (the
  published g(θ)), "theta" (uniform in θ) and "tan" (uniform in tan θ), one quadrant, every ring;
- curves.png: the normalised lens curves P_ξ(θ) = ρ_ξ(θ) / ρ_ξ(θ_max) for a few ξ, and g(θ) (published and paper
  constants) beside θ and tan θ, each normalised to 1 at θ_max;
- sparsity.png and sparsity.csv: the largest gap (px) between neighbouring rings (`sampling.sparsity`) and between
  neighbouring azimuths on the outer ring, against ξ, for each spacing; the csv also holds the ring radii's
  smallest gap and the paper's eq. 6 objective of the g constants.

The δ1-vs-ξ curves of models trained with each spacing come from training runs (`train.py --spacing`), not from
here (docs/training.md).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import lens, sampling
from darswin_jax.experiments import write_csv

__all__ = ["SPACING_LABELS", "sparsity_rows", "write_figures"]

SPACING_LABELS = {"g": "g(θ) (published)", "theta": "θ", "tan": "tan θ"}
# ξ values of the sparsity curve: the test sets' 0, 0.05, ..., 1 (docs/reference.md#data).
SPARSITY_XIS = tuple(np.round(np.linspace(0.0, 1.0, 21), 2))


def sparsity_rows(xis=SPARSITY_XIS, *, image_size: int = 64, **grid_options) -> list[dict]:
    """One row per (spacing, ξ): the largest ring gap, the smallest ring gap and the outer azimuth gap in px."""
    rows = []
    for spacing in sampling.SPACINGS:
        opts = dict(spacing=spacing, image_size=image_size, **grid_options)
        gaps = jax.jit(jax.vmap(lambda x, o=opts: sampling.sample_gaps(x, **o)))(jnp.asarray(xis, jnp.float32))
        num_rings = sampling.grid_sizes(
            grid_options.get("radius_cuts", 16),
            grid_options.get("azimuth_cuts", 64),
            grid_options.get("samples_per_patch", (25, 4)),
        )[0]
        ring_opts = dict(spacing=spacing, image_size=image_size, num_rings=num_rings)
        radii = jax.jit(jax.vmap(lambda x, o=ring_opts: sampling.ring_radii(x, **o)))(jnp.asarray(xis, jnp.float32))
        smallest = np.asarray(jnp.min(jnp.diff(radii, axis=1), axis=1))
        for i, xi in enumerate(xis):
            rows.append(
                {
                    "spacing": spacing,
                    "xi": float(xi),
                    "max_radial_gap_px": float(gaps["radial"][i]),
                    "min_radial_gap_px": float(smallest[i]),
                    "azimuthal_gap_px": float(gaps["azimuthal"][i]),
                }
            )
    return rows


def _plot_samples(ax, xi: float, spacing: str, image_size: int) -> None:
    grid = np.asarray(sampling.polar_grid(xi, spacing=spacing, image_size=image_size))  # (400, 256, 2) (row, col)
    quarter = grid[:, : grid.shape[1] // 4 + 1]  # φ from 0 (down) to 90° (right)
    half = image_size / 2
    ax.scatter(quarter[..., 1].ravel() + half, quarter[..., 0].ravel() + half, s=0.15, c="k", linewidths=0)
    theta = np.linspace(0, np.pi / 2, 100)
    ax.plot(half + half * np.sin(theta), half + half * np.cos(theta), lw=0.6, c="tab:red")  # the FOV circle
    ax.set_xlim(half - 1, image_size + 1)
    ax.set_ylim(half - 1, image_size + 1)
    ax.invert_yaxis()
    ax.set_aspect("equal")
    gap = float(sampling.sparsity(xi, spacing=spacing, image_size=image_size))
    ax.set_title(f"ξ = {xi:g}, {SPACING_LABELS[spacing]}\nlargest ring gap {gap:.2f} px", fontsize=9)
    ax.tick_params(labelsize=7)


def write_figures(out: pathlib.Path, *, image_size: int = 64) -> list[pathlib.Path]:
    """The three figures and the csv into `out` (created); → the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []

    fig, axes = plt.subplots(2, 3, figsize=(10, 7.6), dpi=110)
    for r, xi in enumerate((0.0, 1.0)):
        for c, spacing in enumerate(sampling.SPACINGS):
            _plot_samples(axes[r, c], xi, spacing, image_size)
    fig.suptitle("Polar sample positions (one quadrant of the 64 px image, every ring, φ = 0 pointing down)")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    paths.append(out / "samples.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    theta_max = lens.max_angle(lens.DEFAULT_FOV_DEG)
    theta = np.linspace(0.0, theta_max, 400)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for xi in (0.0, 0.25, 0.5, 0.75, 1.0):
        a.plot(np.degrees(theta), lens.unified_radius_np(theta, xi) / lens.unified_radius_np(theta_max, xi),
               label=f"ξ = {xi:g}")  # fmt: skip
    a.set(xlabel="incidence angle θ (deg)", ylabel="image radius / radius at θ_max",
          title="unified lens curves P_ξ(θ), normalised")  # fmt: skip
    a.legend(fontsize=8)
    for name, params in sampling.G_PARAMS.items():
        g = sampling.g_function(theta, params, theta_max=theta_max)
        label = f"g(θ), {name} constants (eq. 6: {sampling.g_objective(params):.2f})"
        b.plot(np.degrees(theta), g / g[-1], label=label)
    b.plot(np.degrees(theta), theta / theta_max, "--", label="θ")
    b.plot(np.degrees(theta), np.tan(theta) / np.tan(theta_max), ":", label="tan θ")
    b.set(xlabel="incidence angle θ (deg)", ylabel="normalised to 1 at θ_max",
          title="the functions the rings are uniform in")  # fmt: skip
    b.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "curves.png")
    fig.savefig(paths[-1])
    plt.close(fig)

    rows = sparsity_rows(image_size=image_size)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for spacing in sampling.SPACINGS:
        sel = [r for r in rows if r["spacing"] == spacing]
        xs = [r["xi"] for r in sel]
        a.plot(xs, [r["max_radial_gap_px"] for r in sel], "o-", ms=3, label=SPACING_LABELS[spacing])
        b.plot(xs, [r["min_radial_gap_px"] for r in sel], "o-", ms=3, label=SPACING_LABELS[spacing])
    a.axhline(rows[0]["azimuthal_gap_px"], c="grey", lw=0.8, ls="--", label="azimuth gap on the outer ring")
    a.set(xlabel="ξ", ylabel="px", title="sparsity: largest gap between neighbouring rings")
    b.set(xlabel="ξ", ylabel="px", title="smallest gap between neighbouring rings")
    a.legend(fontsize=8)
    b.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "sparsity.png")
    fig.savefig(paths[-1])
    plt.close(fig)
    paths.append(write_csv(out / "sparsity.csv", rows))
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m darswin_jax.experiments.sampling_figures", description=__doc__.split("\n")[0]
    )
    p.add_argument("--out", default="docs/results/sampling", help="output folder (default docs/results/sampling)")
    args = p.parse_args(argv)
    paths = write_figures(pathlib.Path(args.out))
    rows = sparsity_rows(xis=(0.0, 0.5, 1.0))
    print("largest ring gap (px)   xi=0    xi=0.5  xi=1")
    for spacing in sampling.SPACINGS:
        gaps = [r["max_radial_gap_px"] for r in rows if r["spacing"] == spacing]
        print(f"  {SPACING_LABELS[spacing]:<20} " + "  ".join(f"{g:6.3f}" for g in gaps))
    for path in paths:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
