"""Controlled training runs at one fixed budget: which part of the recipe or the network limits learning.

    python -m darswin_jax.experiments.learning run [--only NAME ...]   # train + evaluate each row (4-9 min each)
    python -m darswin_jax.experiments.learning summary --out docs/results/learning
    python -m darswin_jax.experiments.learning curve --workdir runs/latest --out docs/results/default/curve.png
    python -m darswin_jax.experiments.learning fit --workdir runs/latest --out docs/results/default/fit.csv
    python -m darswin_jax.experiments.learning scale --workdir runs/latest --xi 0 0.6 1   # error from scale alone
    python -m darswin_jax.experiments.learning output-path --xi 0.6 --out docs/results/output_path/fit.csv

Each row is `train.py --xi-band medium` with the row's flags on top of a common base (AdamW 1e-3, 50 warm-up
steps, batch 16, 500 steps, seed 0: the same data order, so the curves are comparable), then `evaluate.py` on
ξ = 0, 0.3, 0.6, 0.9, 1.0. The summary writes <out>.csv (one line per row: validation δ1 at each logged step's
end, test δ1 / AbsRel per ξ, images per second) and <out>.png (validation δ1 and smoothed training loss against
step for every row). `fit` scores a run on its own training panoramas and on the test panoramas, rendered alike
(fixed ξ, yaw 0): the gap between the two is how much the model overfits its training scenes. `output-path` bounds
what DarSwin-Unet's decoder output can express: free decoder tokens per image, fitted with the final expansion, the
unprojection and the head of the default config to given depth maps (no encoder, no image).
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
from typing import Any

from darswin_jax.experiments import write_csv

# Every row starts from scratch (--init-from none) unless its flags say otherwise (d10, d17).
BASE = ["--optimizer", "adamw", "--lr", "1e-3", "--warmup-steps", "50", "--batch-size", "16", "--steps", "500",
        "--val-every", "100", "--init-from", "none"]  # fmt: skip
# The second study ("d" rows): the quick recipe of train.py (the lens-invariant decoder, flip augmentation) at
# 1500 steps from scratch, where runs are well past the image-blind floor and still 11 minutes each. (The
# default is now this recipe after an 800-step encoder pre-training: row d17.)
# pos_conv pinned off: the rows were measured before it joined the default (docs/training.md point 9).
BASE_DEFAULT = ["--steps", "1500", "--val-every", "250", "--init-from", "none", "--set", "pos_conv=false"]
EVAL_XIS = ("0.0", "0.3", "0.6", "0.9", "1.0")

# name → (what it changes, flags after BASE; later flags override earlier ones)
ROWS: dict[str, tuple[str, list[str]]] = {
    "e0_base": ("base: tiny, AdamW 1e-3, warm-up 50, batch 16", []),
    "e0_seed1": ("base, seed 1 (run-to-run spread)", ["--seed", "1"]),
    "e4_lr3": ("AdamW lr 3e-3", ["--lr", "3e-3"]),
    "e5_dp0": ("no drop path", ["--set", "drop_path_rate=0"]),
    "e8_posconv": ("a depthwise 3x3 token-grid conv at the start of every stage", ["--set", "pos_conv=true"]),
    "e9_r128": ("fisheyes rendered at 128 px before the resize to 64 (not 512)", ["--render-size", "128"]),
    "e10_lam05": ("SILog λ 0.5 in the training loss (more weight on absolute scale)", ["--silog-lambda", "0.5"]),
    "d0_base": ("default recipe at 1500 steps", []),
    "d1_posconv": ("+ a depthwise 3x3 token-grid conv at the start of every stage", ["--set", "pos_conv=true"]),
    "d5_c32": ("+ embed dim 32, heads 1,2,4,8", ["--set", "embed_dim=32", "--set", "num_heads=1,2,4,8"]),
    "d6_pk3": ("+ 9x4 samples per patch (patch kernel 3,2)", ["--set", "patch_kernel=3,2"]),
    # The sampling ablation (paper fig. 12; d0_base is its g row).
    "d7_theta": ("rings uniform in θ (spacing theta)", ["--spacing", "theta"]),
    "d8_tan": ("rings uniform in tan θ (spacing tan)", ["--spacing", "tan"]),
    # Needs the pre-training run first: python pretrain.py --xi-band medium --workdir runs/pre/pt_medium
    "d10_pre": ("+ the encoder of pretrain.py --xi-band medium (runs/pre/pt_medium)",
                ["--init-from", "runs/pre/pt_medium"]),
    # More scenes: 1020 training panoramas instead of 255; the 85/15 split then holds 180 other test panoramas.
    "d11_scenes": ("+ 1200 built-in panoramas (1020 train; its own 180 test panoramas)", ["--panoramas", "1200"]),
    # Needs a shorter pre-training first: python pretrain.py --xi-band medium --steps 800 --workdir runs/pre/pt800
    "d17_pre800": ("+ the encoder of pretrain.py --xi-band medium --steps 800 (runs/pre/pt800)",
                   ["--init-from", "runs/pre/pt800"]),
    # The same recipe for two baselines: is the slow start the transformer's, or the polar tokens'?
    "d14_swin": ("Cartesian Swin-Unet (swin-unet, tiny), same recipe", ["--model", "swin-unet"]),
    "d15_cnn": ("plain convolutional U-Net (cnn-unet, tiny), same recipe", ["--model", "cnn-unet"]),
}  # fmt: skip


def run_rows(names: list[str], root: pathlib.Path) -> None:
    from darswin_jax.train.cli import evaluate_main, train_main

    for name in names:
        _, flags = ROWS[name]
        base = BASE_DEFAULT if name.startswith("d") else BASE
        workdir = root / name
        if (workdir / "eval" / "metrics.csv").exists():
            print(f"{name}: done already ({workdir})")
            continue
        if (workdir / "run.json").exists():  # interrupted: continue it with its saved configuration
            code = train_main(["--resume", "--workdir", str(workdir), "--no-progress"])
        else:
            code = train_main(["--xi-band", "medium", "--workdir", str(workdir), "--no-progress", *base, *flags])
        if code:
            raise SystemExit(f"{name}: train.py exited {code}")
        evaluate_main(["--workdir", str(workdir), "--xi", *EVAL_XIS, "--no-progress", "--no-floor"])


def _records(workdir: pathlib.Path) -> list[dict]:
    path = workdir / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def summarize(root: pathlib.Path, out: pathlib.Path, names: list[str]) -> pathlib.Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows, curves = [], {}
    for name in names:
        recs = _records(root / name)
        if not recs:
            continue
        val = [(r["step"], r["val_delta1"]) for r in recs if "val_delta1" in r]
        loss = [(r["step"], r["loss"]) for r in recs if "loss" in r]
        speed = [r["images_per_s"] for r in recs if r.get("images_per_s")]
        row = {"name": name, "change": ROWS.get(name, ("?",))[0]}
        for step, v in val:
            row[f"val_delta1_{step}"] = round(v, 4)
        row["loss_last50"] = round(float(np.mean([v for s, v in loss if s > loss[-1][0] - 50])), 4)
        row["images_per_s_median"] = round(float(np.median(speed)), 1) if speed else ""
        metrics = root / name / "eval" / "metrics.csv"
        if metrics.exists():
            for r in csv.DictReader(metrics.open()):
                xi = float(r["xi"])
                row[f"test_delta1_xi{xi:g}"] = round(float(r["delta1"]), 4)
                row[f"test_abs_rel_xi{xi:g}"] = round(float(r["abs_rel"]), 4)
        rows.append(row)
        curves[name] = (val, loss)
    write_csv(out.with_suffix(".csv"), rows)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for i, (name, (val, loss)) in enumerate(curves.items()):
        if val:
            a.plot(*zip(*val, strict=True), "o-", ms=3, color=f"C{i}", label=name)
        s, v = np.asarray(loss).T
        k = min(10, len(v))
        b.plot(s[k - 1 :], np.convolve(v, np.ones(k) / k, "valid"), color=f"C{i}", label=name)
    a.set(xlabel="step", ylabel="validation δ1 (16 held-out, in band)", title="validation δ1")
    b.set(xlabel="step", ylabel="training SILog (running mean of 10 logs)", title="training loss")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"))
    plt.close(fig)
    return out.with_suffix(".csv")


def curve(workdir: pathlib.Path, out: pathlib.Path, *, floor_delta1: float | None = None) -> pathlib.Path:
    """One run's learning curve: validation δ1 and AbsRel, and the training loss (running mean), against step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    recs = _records(workdir)
    if not recs:
        raise FileNotFoundError(f"{workdir / 'metrics.jsonl'} has no records")
    val = np.asarray([(r["step"], r["val_delta1"], r["val_abs_rel"]) for r in recs if "val_delta1" in r])
    loss = np.asarray([(r["step"], r["loss"]) for r in recs if "loss" in r])
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    a.plot(val[:, 0], val[:, 1], "o-", ms=3, label="validation δ1")
    a.plot(val[:, 0], val[:, 2], "s-", ms=3, label="validation AbsRel")
    if floor_delta1 is not None:
        a.axhline(floor_delta1, ls="--", color="0.4", label="δ1 of the per-pixel mean map (ξ = 0.6 test)")
    k = min(20, len(loss))
    b.plot(loss[:, 0], loss[:, 1], color="0.8", lw=0.8, label="logged batch")
    b.plot(loss[k - 1 :, 0], np.convolve(loss[:, 1], np.ones(k) / k, "valid"), label=f"running mean of {k}")
    a.set(xlabel="step", title="validation (16 held-out fisheyes in the band)")
    b.set(xlabel="step", ylabel="training SILog", title="training loss")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _load_for_scoring(workdir: pathlib.Path):
    """(predictor, run config, data source) of a run's latest checkpoint, for scoring it on rendered test sets."""
    import jax

    from darswin_jax.data import open_source
    from darswin_jax.models.io import load_run
    from darswin_jax.train.inference import Predictor, data_mesh

    model, config, run, _ = load_run(workdir)
    predictor = Predictor(model, run.model, config, mesh=data_mesh(jax.local_devices()))
    return predictor, run, open_source(run.data, **run.data_options)


def fit(workdir: pathlib.Path, xis: list[float], out: pathlib.Path, *, num_images: int = 64) -> pathlib.Path:
    """δ1 / AbsRel of a run on the first `num_images` panoramas of its training and of its test split at each ξ."""
    from darswin_jax.data import test_set
    from darswin_jax.train.evaluate import benchmark_render_options
    from darswin_jax.train.inference import evaluate_test_set

    predictor, run, source = _load_for_scoring(workdir)
    rows = []
    for split in ("train", "test"):
        for xi in xis:
            data = test_set(source, xi, split=split, **benchmark_render_options(run))
            n = min(num_images, len(data["xi"]))
            m = evaluate_test_set(predictor, data, num_images=n)
            rows.append({"split": split, "xi": xi, "images": n, "delta1": m["delta1"], "abs_rel": m["abs_rel"]})
            print(
                f"{split:5s} xi {xi:.2f}  {n} images  delta1 {m['delta1']:.3f}  AbsRel {m['abs_rel']:.3f}", flush=True
            )
    return write_csv(out, rows)


def scale_aligned_metrics(pred, depth, mask) -> tuple[dict, dict, Any]:
    """Mean depth metrics of (B, H, W) predictions as they are and after scaling each image by median(truth) /
    median(prediction) over its valid pixels; and that per-image ratio (B,)."""
    import numpy as np

    from darswin_jax.metrics import depth_metrics, mean_metrics, valid_pixels

    pred, depth = np.asarray(pred, np.float32), np.asarray(depth, np.float32)
    valid = np.asarray(valid_pixels(depth, np.asarray(mask)))
    ratio = np.array([np.median(t[v]) / np.median(q[v]) for q, t, v in zip(pred, depth, valid, strict=True)])
    aligned = (pred * ratio[:, None, None]).astype(np.float32)

    def scores(p):
        return mean_metrics({k: np.asarray(v) for k, v in depth_metrics(p, depth, mask).items()})

    return scores(pred), scores(aligned), ratio


def scale(workdir: pathlib.Path, xis: list[float], out: pathlib.Path) -> pathlib.Path:
    """How much of a run's test error is the scale of each image: δ1 / AbsRel as predicted and after scaling each
    prediction by median(truth) / median(prediction) over its valid pixels (the usual scale-aligned score), and
    the spread (std of log) of that per-image ratio. The training loss (SILog, λ = 0.85) sees only 15 % of a
    log-scale error, while δ1 and AbsRel see all of it."""
    import numpy as np

    from darswin_jax.data import test_set
    from darswin_jax.train.evaluate import benchmark_render_options

    predictor, run, source = _load_for_scoring(workdir)
    rows = []
    for xi in xis:
        data = test_set(source, xi, split="test", **benchmark_render_options(run))
        n = len(data["xi"])
        pred = predictor.predict(np.asarray(data["image"]), np.asarray(data["xi"]))
        raw, aligned, ratio = scale_aligned_metrics(pred, np.asarray(data["depth"]), np.asarray(data["mask"]))
        row = {"xi": xi, "images": n, "delta1": raw["delta1"], "abs_rel": raw["abs_rel"],
               "delta1_median_scaled": aligned["delta1"], "abs_rel_median_scaled": aligned["abs_rel"],
               "log_scale_ratio_mean": float(np.mean(np.log(ratio))),
               "log_scale_ratio_std": float(np.std(np.log(ratio)))}  # fmt: skip
        rows.append(row)
        print(
            f"xi {xi:.2f}  {n} images  δ1 {row['delta1']:.3f} → {row['delta1_median_scaled']:.3f} median-scaled, "
            f"AbsRel {row['abs_rel']:.3f} → {row['abs_rel_median_scaled']:.3f}; log scale ratio "
            f"{row['log_scale_ratio_mean']:+.3f} ± {row['log_scale_ratio_std']:.3f}",
            flush=True,
        )
    return write_csv(out, rows)


def fit_output_path(
    xi: float,
    *,
    num_images: int = 32,
    steps: int = 1000,
    lr: float = 3e-3,
    log_every: int = 100,
    overrides: dict | None = None,
    seed: int = 0,
    source=None,
    render_size: int = 512,
) -> list[dict]:
    """How low DarSwin-Unet's output path can bring the training loss: per image a free (H·W, C) grid of decoder
    tokens, fitted by Adam together with the final expansion, the unprojection and the head of the default config
    (tiny, per-pixel head, polar-cell unprojection; `overrides` on top) to the depth maps of the first `num_images`
    training panoramas at ξ (yaw 0). Rows: the SILog every `log_every` steps, then the fitted maps' δ1 and AbsRel,
    beside the SILog and δ1 of the images' per-pixel mean depth map (the image-blind floor of the same maps).
    `source`: the panoramas (default the built-in scenes of the depth runs)."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from darswin_jax.data import open_source, test_set
    from darswin_jax.metrics import depth_metrics, mean_metrics
    from darswin_jax.models.config import get_config
    from darswin_jax.models.darswin_unet import FinalExpansion, ResidualHead
    from darswin_jax.models.io import knn_tables
    from darswin_jax.train.cli import QUICK
    from darswin_jax.train.losses import silog_loss

    cfg = get_config(QUICK["config"], **{**QUICK["overrides"], **(overrides or {})})
    source = open_source(None) if source is None else source  # the built-in scene set
    maps = test_set(source, xi, split="train", render_size=render_size)
    n = min(num_images, len(maps["xi"]))
    depth, mask = jnp.asarray(maps["depth"][:n]), jnp.asarray(maps["mask"][:n])
    table = knn_tables("darswin-unet", cfg, jnp.full((n,), xi, jnp.float32))
    size, c = cfg.image_size, cfg.embed_dim

    class OutputPath(nnx.Module):
        def __init__(self, rngs: nnx.Rngs):
            shape = (n, cfg.radius_cuts * cfg.azimuth_cuts, c)
            self.tokens = nnx.Param(jax.random.normal(rngs.params(), shape))
            self.expansion = FinalExpansion(cfg, rngs=rngs)
            self.head = ResidualHead(cfg, rngs=rngs)

        def __call__(self):
            feats = self.expansion(self.tokens[...], table).reshape(n, size, size, c)
            return cfg.max_depth * jax.nn.sigmoid(self.head(feats))

    path = OutputPath(nnx.Rngs(params=seed))
    path.train()
    opt = nnx.Optimizer(path, optax.adam(lr), wrt=nnx.Param)

    @nnx.jit
    def step(path, opt):
        loss, grads = nnx.value_and_grad(lambda m: silog_loss(m(), depth, mask))(path)
        opt.update(path, grads)
        return loss

    mean_map = jnp.broadcast_to(jnp.sum(depth * mask, 0) / jnp.maximum(jnp.sum(mask, 0), 1), depth.shape).clip(1e-3)
    floor = {"silog": float(silog_loss(mean_map, depth, mask)), **mean_metrics(depth_metrics(mean_map, depth, mask))}
    rows = []
    for i in range(steps + 1):
        loss = float(step(path, opt)) if i < steps else float(silog_loss(path(), depth, mask))
        if i % log_every == 0 or i == steps:
            rows.append({"xi": xi, "images": n, "step": i, "silog": loss, "floor_silog": floor["silog"]})
            print(f"xi {xi:.2f}  step {i:5d}  SILog {loss:.4f}  (mean-map floor {floor['silog']:.4f})", flush=True)
    path.eval()
    scores = mean_metrics(depth_metrics(path(), depth, mask))
    rows[-1].update(delta1=scores["delta1"], abs_rel=scores["abs_rel"], floor_delta1=floor["delta1"])
    print(f"xi {xi:.2f}  fitted δ1 {scores['delta1']:.4f}  AbsRel {scores['abs_rel']:.4f}  "
          f"(mean-map floor δ1 {floor['delta1']:.4f})", flush=True)  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m darswin_jax.experiments.learning", description=__doc__.split("\n")[0])
    p.add_argument("command", choices=["run", "summary", "curve", "fit", "scale", "output-path"])
    p.add_argument("--xi", nargs="+", type=float, default=[0.0, 0.6], help="fit: test ξ values (default 0 0.6)")
    p.add_argument(
        "--num-images",
        type=int,
        default=None,
        help="fit: panoramas per split (default 64); output-path: depth maps fitted (default 32)",
    )
    p.add_argument("--steps", type=int, default=1000, help="output-path: Adam steps (default 1000)")
    p.add_argument("--workdir", default="runs/latest", help="curve: the run folder (default runs/latest)")
    p.add_argument("--floor", type=float, default=None, help="curve: a δ1 floor to draw as a reference line")
    p.add_argument("--only", nargs="+", choices=list(ROWS), default=None, help="only these rows")
    p.add_argument("--root", default="runs/exp", help="folder of the rows' run folders (default runs/exp)")
    p.add_argument("--out", default="docs/results/learning", help="summary path without suffix")
    args = p.parse_args(argv)
    names = args.only or list(ROWS)
    root = pathlib.Path(args.root)
    if args.command == "run":
        run_rows(names, root)
    elif args.command == "scale":
        out = args.out if args.out != p.get_default("out") else pathlib.Path(args.workdir) / "eval/scale.csv"
        print(f"wrote {scale(pathlib.Path(args.workdir), args.xi, pathlib.Path(out))}")
    elif args.command == "fit":
        out = pathlib.Path(
            args.out if args.out != p.get_default("out") else pathlib.Path(args.workdir) / "eval/fit.csv"
        )
        num_images = 64 if args.num_images is None else args.num_images
        print(f"wrote {fit(pathlib.Path(args.workdir), args.xi, out, num_images=num_images)}")
    elif args.command == "output-path":
        if args.out == p.get_default("out"):
            p.error("output-path: give --out, the CSV to write")
        num_images = 32 if args.num_images is None else args.num_images
        rows = [r for xi in args.xi for r in fit_output_path(xi, num_images=num_images, steps=args.steps)]
        print(f"wrote {write_csv(pathlib.Path(args.out), rows)}")
    elif args.command == "curve":
        print(f"wrote {curve(pathlib.Path(args.workdir), pathlib.Path(args.out), floor_delta1=args.floor)}")
    else:
        print(f"wrote {summarize(root, pathlib.Path(args.out), names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
