"""The paper's zero-shot experiment as one command: train every (model, band) pair, evaluate each on the test ξ,
tabulate, and draw the paper's figure (fig. 9 for δ1, fig. 1 for AbsRel).

    python -m darswin_jax.experiments.zero_shot --preset cpu --models darswin-unet swin-unet cnn-unet \\
        --bands low medium high                                  # built-in data, CPU-sized configs
    python -m darswin_jax.experiments.zero_shot --preset cpu-pretrained ...   # every encoder pre-trained first
    python -m darswin_jax.experiments.zero_shot --preset paper --data /data/panoramas   # published sizes
    python -m darswin_jax.experiments.zero_shot --plot-only      # redraw figures and table.md from the CSVs in --out
    python -m darswin_jax.experiments.zero_shot --collect-only   # tabulate the pairs evaluated so far, train nothing
    python -m darswin_jax.experiments.zero_shot --collect-only --root runs/variant --pairs-from docs/results/X
                                      # the variant's pairs beside the others of an earlier output folder
    python -m darswin_jax.experiments.zero_shot --over-seeds docs/results/A docs/results/B --out docs/results/C
                                      # mean and spread over seeds (one output folder per seed), and the goal

Run folders are <root>/<model>-<band> (default root runs/zero_shot for the cpu preset, runs/zero_shot_<preset>
for the others). A pair whose training finished is not trained
again, an interrupted one resumes from its checkpoint (`train.py --resume`), and an evaluation that already holds
every requested ξ is reused, so the command can be stopped and restarted at any point. Drivers started side by
side on one root share the grid out (each pair is locked while it runs). Outputs in --out (default
docs/results/zero_shot): zero_shot.csv and .md (model, band, ξ, δ1, AbsRel), summary.csv and .md (per pair: the
in-band δ1 (mean over the test ξ inside the band), the worst δ1 over ξ in [0, 1] and its drop from in band, the
mean out-of-band δ1, and the same for AbsRel), table.md (the README's table: in band, four ξ, worst; the best of
each band in bold), floor.csv (the image-blind floors per ξ), delta1.png and abs_rel.png (one panel per band, one
curve per model, the band shaded, the per-pixel mean-map floor dashed), training.csv and training.png (each
evaluated pair's training loss and validation δ1 against the step, from its metrics.csv).

Presets: "cpu" is train.py's default recipe from scratch (the CPU configs, the same steps, batch and optimiser, hence
the same number of training images, for every model; --init-from none); "cpu-pretrained" is the same after each
model's encoder is pre-trained on the built-in classification scenes with one recipe (--init-from auto: the
paper pre-trains every encoder, on ImageNet; swin-unet and swin-upernet share their cached pre-training);
"paper" is --config paper with the published recipe.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import pathlib
import shlex
import sys
from collections.abc import Iterable, Sequence

from darswin_jax._lock import file_lock
from darswin_jax.experiments import write_csv

__all__ = [
    "DEFAULT_MODELS", "PRESETS", "preset_args", "run_pair", "run_grid", "summarize", "collect_curves", "plot",
    "model_colours", "over_seeds", "write_over_seeds", "GOAL_SUBJECT", "GOAL_IN_BAND_MARGIN", "main",
]  # fmt: skip

DEFAULT_MODELS = ("darswin-unet", "swin-unet", "swin-undis-unet", "cnn-unet")
# Every depth model of the registry (models.io.MODELS; literal so that plotting needs no JAX) in a fixed order, so
# that a model has one colour in every figure, whichever others are drawn.
_COLOUR_ORDER = (*DEFAULT_MODELS, "swin-upernet", "swin-undis-upernet", "dat-upernet")
PRESETS = ("cpu", "cpu-pretrained", "paper")


def preset_args(preset: str) -> list[str]:
    """train.py flags of a preset (besides --model, --xi-band and --workdir): "cpu" and "cpu-pretrained" are the
    default recipe (`train.recipes.DEFAULT`; each model's own CPU config: DarSwin-Unet's `default`, a baseline's
    `tiny`) from scratch or after each encoder's pre-training, "paper" the published model and recipe."""
    from darswin_jax.train.recipes import DEFAULT as q

    if preset in ("cpu", "cpu-pretrained"):
        return ["--steps", str(q.steps), "--batch-size", str(q.batch_size), "--optimizer", q.optimizer,
                "--lr", str(q.lr), "--warmup-steps", str(q.warmup_steps), "--augment", q.augment,
                "--init-from", "none" if preset == "cpu" else "auto"]  # fmt: skip
    if preset == "paper":
        return ["--config", "paper"]
    raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")


def _evaluated(metrics: pathlib.Path, xis: Sequence[float]) -> bool:
    if not metrics.is_file():
        return False
    have = {round(float(r["xi"]), 4) for r in csv.DictReader(metrics.open())}
    return all(round(x, 4) in have for x in xis)


def run_pair(
    model: str,
    band: str,
    root: pathlib.Path,
    train_args: list[str],
    xis: Sequence[float],
    eval_args: Sequence[str] = (),
    *,
    progress: bool = True,
) -> pathlib.Path:
    """Train (or resume, or reuse) and evaluate one (model, band) pair; → its run folder."""
    from darswin_jax.experiments import train_once
    from darswin_jax.train.cli import evaluate_main

    workdir = root / f"{model}-{band}"
    argv = ["--model", model, "--xi-band", band, *train_args]
    train_once(workdir, argv, workdir / "zero_shot.json", "zero_shot", f"{model} / {band}", progress=progress)
    bar = [] if progress else ["--no-progress"]
    if not _evaluated(workdir / "eval" / "metrics.csv", xis):
        print(f"[zero_shot] {model} / {band}: evaluating on {len(xis)} test ξ", flush=True)
        code = evaluate_main(["--workdir", str(workdir), "--xi", *(f"{x:g}" for x in xis), *eval_args, *bar])
        if code:
            raise SystemExit(f"[zero_shot] {model} / {band}: evaluate.py exited with status {code}")
    else:
        print(f"[zero_shot] {model} / {band}: finished run and evaluation reused ({workdir})", flush=True)
    return workdir


def run_grid(
    models: Sequence[str],
    bands: Sequence[str],
    root: pathlib.Path,
    train_args: list[str],
    xis: Sequence[float],
    eval_args: Sequence[str] = (),
    *,
    progress: bool = True,
) -> list[pathlib.Path]:
    """`run_pair` for every (model, band), band by band; → the run folders.

    Each pair is locked (<root>/<model>-<band>.lock) while it trains, so drivers started side by side on one root
    share out the grid: a pair another driver holds is skipped, and waited for once every other pair is done."""

    def lock(model: str, band: str) -> pathlib.Path:
        return root / f"{model}-{band}.lock"  # beside the pair's run folder

    deferred, done = [], []
    for band in bands:
        for model in models:
            with file_lock(lock(model, band), blocking=False) as held:
                if held:
                    done.append(run_pair(model, band, root, train_args, xis, eval_args, progress=progress))
                    continue
            print(f"[zero_shot] {model} / {band}: another driver holds it; back to it after the others", flush=True)
            deferred.append((model, band))
    for model, band in deferred:  # another driver's: wait for it, then reuse (or resume, had that driver died)
        waiting = f"[zero_shot] {model} / {band}: waiting for the driver that holds it"
        with file_lock(lock(model, band), waiting=waiting):
            done.append(run_pair(model, band, root, train_args, xis, eval_args, progress=progress))
    return done


def _xi_bands() -> dict[str, tuple[float, float]]:
    from darswin_jax.data.bands import XI_BANDS

    return XI_BANDS


def _band_range(band: str) -> tuple[float, float]:
    return _xi_bands()[band]


def summarize(rows: list[dict]) -> list[dict]:
    """Per (model, band): in-band δ1 / AbsRel (mean over the test ξ in the band), the worst δ1 over ξ in [0, 1]
    and its drop from in band, the mean out-of-band δ1 / AbsRel; unrounded."""
    out = []
    pairs = dict.fromkeys((r["model"], r["band"]) for r in rows)
    for model, band in pairs:
        lo, hi = _band_range(band)
        mine = [r for r in rows if r["model"] == model and r["band"] == band]
        inside = [r for r in mine if lo - 1e-9 <= r["xi"] <= hi + 1e-9]
        outside = [r for r in mine if not lo - 1e-9 <= r["xi"] <= hi + 1e-9]
        unit = [r for r in mine if 0.0 <= r["xi"] <= 1.0]

        def mean(rs, key):
            return sum(r[key] for r in rs) / len(rs) if rs else ""

        worst = min(unit, key=lambda r: r["delta1"]) if unit else None
        in_band = mean(inside, "delta1")
        drop = worst["delta1"] - in_band if worst and inside else ""
        out.append({
            "model": model, "band": band, "in_band_delta1": in_band,
            "worst_delta1": worst["delta1"] if worst else "", "worst_xi": worst["xi"] if worst else "",
            "worst_minus_in_band": drop,
            "out_of_band_delta1": mean(outside, "delta1"), "in_band_abs_rel": mean(inside, "abs_rel"),
            "out_of_band_abs_rel": mean(outside, "abs_rel"), "test_xis": len(mine),
        })  # fmt: skip
    return out


def _rounded(row: dict, digits: int = 4) -> dict:
    """`row` with its floats rounded, for summary.csv; the tables format the unrounded values (no double rounding:
    0.65453 is 0.655, not 0.6545 then 0.654)."""
    return {k: round(v, digits) if isinstance(v, float) else v for k, v in row.items()}


def _markdown(path: pathlib.Path, rows: list[dict]) -> pathlib.Path:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r.get(k, ''):.4f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    path.write_text("\n".join(lines) + "\n")
    return path


# The readable table's columns: the paper's four lenses of its figure at a glance, besides the summary.
TABLE_XIS = (0.0, 0.3, 0.6, 1.0)
LABELS = {"swin-unet": "swin-unet (Cartesian)", "swin-undis-unet": "swin-undis-unet (cubemap)"}


def readable_table(rows: list[dict], summary: list[dict]) -> str:
    """The Markdown table of the README: per pair, band by band, in-band δ1 and AbsRel, δ1 at `TABLE_XIS` (those
    evaluated), the worst δ1 over [0, 1] and worst − in band; bold the best of its band in each column (the
    flattest for the last)."""
    at = {(r["model"], r["band"], round(r["xi"], 4)): r["delta1"] for r in rows}
    xis = [x for x in TABLE_XIS if any(k[2] == x for k in at)]
    head = ["model", "band", "in-band δ1", "AbsRel", *(f"δ1 at ξ = {x:g}" for x in xis), "worst δ1 over [0, 1]",
            "worst − in band"]  # fmt: skip
    table = []
    for s in summary:
        m, b = s["model"], s["band"]
        values = [s["in_band_delta1"], s["in_band_abs_rel"], *(at.get((m, b, x), "") for x in xis),
                  s["worst_delta1"], s["worst_minus_in_band"]]  # fmt: skip
        table.append((m, b, values))
    order = {band: i for i, band in enumerate(_xi_bands())}
    table.sort(key=lambda t: order.get(t[1], len(order)))  # stable: models keep their order within a band
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, b, values in table:
        cells = []
        for j, v in enumerate(values):
            if v == "":
                cells.append("")
                continue
            sign = -1.0 if j == 1 else 1.0  # AbsRel: lower is better
            column = [sign * t[2][j] for t in table if t[1] == b and t[2][j] != ""]
            text = f"{v:.3f}".replace("-", "−")
            cells.append(f"**{text}**" if len(column) > 1 and sign * v == max(column) else text)
        lines.append(f"| {LABELS.get(m, m)} | {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def collect(root: pathlib.Path, models: Sequence[str], bands: Sequence[str], xis: Sequence[float]) -> tuple:
    """The (model, band, ξ, δ1, AbsRel) rows and the floor rows (from the first evaluated run) of finished pairs."""
    rows, floor = [], []
    for model in models:
        for band in bands:
            ev = root / f"{model}-{band}" / "eval"
            if not (ev / "metrics.csv").is_file():
                continue
            for r in csv.DictReader((ev / "metrics.csv").open()):
                xi = float(r["xi"])
                if any(abs(xi - x) < 1e-6 for x in xis):
                    rows.append({"model": model, "band": band, "xi": xi, "delta1": float(r["delta1"]),
                                 "abs_rel": float(r["abs_rel"])})  # fmt: skip
            if not floor and (ev / "floor.csv").is_file():
                floor = [{k: _number(v) for k, v in r.items()} for r in csv.DictReader((ev / "floor.csv").open())]
    return rows, floor


def pairs_from(
    folder: pathlib.Path,
    have: Iterable[tuple[str, str]],
    models: Sequence[str],
    bands: Sequence[str],
    xis: Sequence[float],
) -> tuple[list[dict], list[dict], list[dict]]:
    """The zero_shot.csv rows (at the ξ of `xis`), training.csv curves and floor.csv rows of an earlier output
    folder, for its (model, band) pairs with a model of `models` and a band of `bands` that are not in `have`."""
    table = folder / "zero_shot.csv"
    if not table.is_file():
        raise FileNotFoundError(f"--pairs-from {folder}: no zero_shot.csv there")
    have = set(have)

    def wanted(r):
        return r["model"] in models and r["band"] in bands and (r["model"], r["band"]) not in have

    rows = [
        r for r in _read(table, ("xi", "delta1", "abs_rel")) if wanted(r) and any(abs(r["xi"] - x) < 1e-6 for x in xis)
    ]
    curves = []
    if (folder / "training.csv").is_file():
        curves = [_curve_row(r["model"], r["band"], r) for r in csv.DictReader((folder / "training.csv").open())
                  if wanted(r)]  # fmt: skip
    floor = _read(folder / "floor.csv", ()) if (folder / "floor.csv").is_file() else []
    return rows, curves, [{k: _number(v) for k, v in r.items()} for r in floor]


def _number(text: str) -> float:
    """A floor.csv cell as a float: an empty one (a column its row predates, e.g. the median-scaled floors of a ξ
    kept from an earlier evaluation) is NaN."""
    return float(text) if text != "" else float("nan")


def _in_order(rows: list[dict], models: Sequence[str], bands: Sequence[str]) -> list[dict]:
    """`rows` sorted by model and band in the order given (stable within a pair)."""
    return sorted(rows, key=lambda r: (models.index(r["model"]), bands.index(r["band"])))


def collect_curves(root: pathlib.Path, pairs: Iterable[tuple[str, str]]) -> list[dict]:
    """The training curves of (model, band) pairs (main: those `collect` found evaluated): (model, band, step, loss,
    val_delta1) rows from each run's metrics.csv, one per logged step (the last, were a step logged twice);
    val_delta1 empty between validations."""
    rows = []
    for model, band in pairs:
        log = root / f"{model}-{band}" / "metrics.csv"
        if not log.is_file():
            continue
        steps = {}
        for r in csv.DictReader(log.open()):
            steps[int(r["step"])] = _curve_row(model, band, r)
        rows += [steps[k] for k in sorted(steps)]
    return rows


def _curve_row(model: str, band: str, r: dict) -> dict:
    """A training-curve row from a CSV record with step, loss and val_delta1 (empty between validations)."""
    val = r.get("val_delta1") or ""
    return {"model": model, "band": band, "step": int(r["step"]), "loss": float(r["loss"]),
            "val_delta1": float(val) if val else ""}  # fmt: skip


def write_tables(out: pathlib.Path, rows: list[dict], floor: list[dict]) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "zero_shot.csv", rows)
    _markdown(out / "zero_shot.md", rows)
    summary = summarize(rows)
    write_csv(out / "summary.csv", [_rounded(r) for r in summary])
    _markdown(out / "summary.md", summary)
    if floor:
        write_csv(out / "floor.csv", floor)
    return summary


def _read(path: pathlib.Path, numeric: Sequence[str]) -> list[dict]:
    return [{k: (float(v) if k in numeric else v) for k, v in r.items()} for r in csv.DictReader(path.open())]


def write_readable_table(out: pathlib.Path) -> pathlib.Path:
    """out/table.md (`readable_table`) from out/zero_shot.csv, in seconds."""
    rows = _read(out / "zero_shot.csv", ("xi", "delta1", "abs_rel"))
    path = out / "table.md"
    path.write_text(readable_table(rows, summarize(rows)))
    return path


def plot(out: pathlib.Path) -> list[pathlib.Path]:
    """delta1.png and abs_rel.png from out/zero_shot.csv (and out/floor.csv when present), in seconds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _read(out / "zero_shot.csv", ("xi", "delta1", "abs_rel"))
    if not rows:
        raise ValueError(f"{out / 'zero_shot.csv'} has no rows")
    floor = _read(out / "floor.csv", ("xi",)) if (out / "floor.csv").is_file() else []
    bands = list(dict.fromkeys(r["band"] for r in rows))
    models = list(dict.fromkeys(r["model"] for r in rows))
    colours = model_colours(models)
    written = []
    for metric, label, floor_key in (
        ("delta1", "δ1 (higher is better)", "per_pixel_mean_delta1"),
        ("abs_rel", "AbsRel (lower is better)", "per_pixel_mean_abs_rel"),
    ):
        fig, axes = _xi_panels(plt, bands)
        for ax, band in zip(axes, bands, strict=True):
            for model in models:
                pts = sorted((r["xi"], r[metric]) for r in rows if r["band"] == band and r["model"] == model)
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", ms=3, color=colours[model], label=model)
            _finish_xi_panel(ax, band, floor, floor_key)
        axes[0].set_ylabel(label)
        written.append(_save_with_legend(fig, axes, out / f"{metric}.png", plt))
    if (out / "training.csv").is_file():
        written.append(_plot_curves(out, models, plt))
    return written


def _xi_panels(plt, bands: Sequence[str]) -> tuple:
    """A figure of one panel per training band against the test ξ, sharing the y axis, each band's ξ range shaded
    (drawn first, so that it heads the legend): → (figure, the row of axes)."""
    size = (4.2 * len(bands) + 1.6, 3.6)  # + the legend's column
    fig, axes = plt.subplots(1, len(bands), figsize=size, dpi=110, squeeze=False, sharey=True)
    for ax, band in zip(axes[0], bands, strict=True):
        lo, hi = _band_range(band)
        ax.axvspan(lo - 0.01, hi + 0.01, color="0.9", zorder=0, label="training band")
    return fig, axes[0]


def _finish_xi_panel(ax, band: str, floor: Sequence[dict], floor_key: str) -> None:
    """After a `_xi_panels` panel's curves: the image-blind floor dashed (floor.csv rows, when they hold
    `floor_key`), the band as its title, the grid."""
    if floor and floor_key in floor[0]:
        fx = sorted((float(r["xi"]), float(r[floor_key])) for r in floor)
        ax.plot(*zip(*fx, strict=True), "--", color="0.4", lw=1, label="image-blind floor (mean map)")
    lo, hi = _band_range(band)
    ax.set(title=f"trained on {band} [{lo:g}, {hi:g}]", xlabel="test ξ")
    ax.grid(alpha=0.3)


def model_colours(models: Sequence[str]) -> dict[str, str]:
    """A matplotlib colour per model: each registered depth model has its own in every figure; other names take C7,
    C8, … in their order in `models`."""
    fixed = {m: f"C{i}" for i, m in enumerate(_COLOUR_ORDER)}
    spare = (f"C{i}" for i in itertools.count(len(_COLOUR_ORDER)))
    return {m: fixed[m] if m in fixed else next(spare) for m in dict.fromkeys(models)}


def _plot_curves(out: pathlib.Path, models: Sequence[str], plt) -> pathlib.Path:
    """training.png from out/training.csv: validation δ1 (top) and training loss (bottom) per band, one curve per
    model, colours as in delta1.png (`model_colours`)."""
    rows = _read(out / "training.csv", ("step", "loss"))
    models = [*models, *(m for m in dict.fromkeys(r["model"] for r in rows) if m not in models)]
    colours = model_colours(models)
    bands = list(dict.fromkeys(r["band"] for r in rows))
    fig, axes = plt.subplots(2, len(bands), figsize=(4.2 * len(bands) + 1.6, 6.4), dpi=110, squeeze=False,
                             sharex=True, sharey="row")  # fmt: skip
    for col, band in enumerate(bands):
        for model in models:
            mine = [r for r in rows if r["band"] == band and r["model"] == model]
            if not mine:
                continue
            val = [(r["step"], float(r["val_delta1"])) for r in mine if r["val_delta1"] != ""]
            if val:
                axes[0][col].plot(*zip(*val, strict=True), "o-", ms=2, color=colours[model], label=model)
            axes[1][col].plot([r["step"] for r in mine], [r["loss"] for r in mine], color=colours[model], lw=0.8)
        lo, hi = _band_range(band)
        axes[0][col].set_title(f"trained on {band} [{lo:g}, {hi:g}]")
        axes[1][col].set_xlabel("step")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("validation δ1 (in band)")
    axes[1][0].set_ylabel("training loss")
    return _save_with_legend(fig, axes[0], out / "training.png", plt)


def _save_with_legend(fig, row, path: pathlib.Path, plt) -> pathlib.Path:
    """One legend for the panels of `row` (a model may be missing from a band: a partial experiment), beside the
    last panel, not on it (seven curves leave no free corner); then save and close."""
    entries = {lab: h for ax in row for h, lab in zip(*ax.get_legend_handles_labels(), strict=True)}
    row[-1].legend(entries.values(), entries.keys(), fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


# The experiment's goal: the subject's worst δ1 over ξ in [0, 1] above every baseline's, and its in-band δ1 within
# this much of the best baseline's.
GOAL_SUBJECT = "darswin-unet"
GOAL_IN_BAND_MARGIN = 0.03


def over_seeds(
    folders: Sequence[pathlib.Path], models: Sequence[str] | None = None, bands: Sequence[str] | None = None
) -> tuple[list[dict], list[dict], list[dict]]:
    """Means and spreads over training seeds, each of `folders` an output folder (its zero_shot.csv) of one seed's pairs
    (a pair in k folders has k seeds): →
    (per (model, band, ξ) rows: the mean, min and max δ1 and the mean AbsRel over the folders holding the pair;
    per (model, band): the number of seeds and the mean, min and max of the in-band and of the worst δ1; per band
    with `GOAL_SUBJECT` and a baseline: the goal's two verdicts on the means, with the per-seed in-band gaps of the
    folders that hold both the subject and the best baseline).

    A pair's statistic is taken per seed, then averaged: the mean worst δ1 is the mean of each seed's worst."""
    seen, per_folder = set(), []
    for folder in map(pathlib.Path, folders):
        if folder.resolve() in seen:
            raise ValueError(f"--over-seeds: {folder} is given twice (its pairs would count as two seeds)")
        seen.add(folder.resolve())
        table = folder / "zero_shot.csv"
        if not table.is_file():
            raise FileNotFoundError(f"--over-seeds {folder}: no zero_shot.csv there")
        rows = [r for r in _read(table, ("xi", "delta1", "abs_rel"))
                if (models is None or r["model"] in models) and (bands is None or r["band"] in bands)]  # fmt: skip
        per_folder.append((rows, {(s["model"], s["band"]): s for s in summarize(rows)}))
    if not any(rows for rows, _ in per_folder):
        raise ValueError(f"--over-seeds: no rows of the models and bands asked for in {[str(f) for f in folders]}")

    def stats(values: list[float], name: str) -> dict:
        return {f"{name}_mean": sum(values) / len(values), f"{name}_min": min(values), f"{name}_max": max(values)}

    curves: dict[tuple, list[dict]] = {}
    for rows, _ in per_folder:
        for r in rows:
            curves.setdefault((r["model"], r["band"], round(r["xi"], 4)), []).append(r)
    xi_rows = [{"model": m, "band": b, "xi": x, "seeds": len(rs), **stats([r["delta1"] for r in rs], "delta1"),
                "abs_rel_mean": sum(r["abs_rel"] for r in rs) / len(rs)}
               for (m, b, x), rs in curves.items()]  # fmt: skip
    pairs: dict[tuple, list[dict]] = {}
    test_xis: dict[tuple, tuple[pathlib.Path, set]] = {}
    for folder, (rows, summary) in zip(folders, per_folder, strict=True):
        for key, s in summary.items():
            if s["in_band_delta1"] == "" or s["worst_delta1"] == "":
                raise ValueError(f"--over-seeds: {folder} has no test ξ of {key[0]} / {key[1]} inside its band "
                                 f"{_band_range(key[1])} or none in [0, 1]; evaluate it there")  # fmt: skip
            xis = {round(r["xi"], 4) for r in rows if (r["model"], r["band"]) == key}
            first, have = test_xis.setdefault(key, (folder, xis))
            if xis != have:  # a mean over other lenses is another statistic
                raise ValueError(f"--over-seeds: {key[0]} / {key[1]} was evaluated at other test ξ in {folder} than "
                                 f"in {first}: {sorted(xis ^ have)}")  # fmt: skip
            pairs.setdefault(key, []).append(s)
    summary = [{"model": m, "band": b, "seeds": len(ss), **stats([s["in_band_delta1"] for s in ss], "in_band_delta1"),
                **stats([s["worst_delta1"] for s in ss], "worst_delta1"),
                "in_band_abs_rel_mean": sum(s["in_band_abs_rel"] for s in ss) / len(ss)}
               for (m, b), ss in pairs.items()]  # fmt: skip
    return xi_rows, summary, _goal(summary, [s for _, s in per_folder])


def _goal(summary: list[dict], per_folder: list[dict]) -> list[dict]:
    """`over_seeds`' verdict rows, one per band that has the subject and at least one baseline."""
    goal = []
    for band in dict.fromkeys(s["band"] for s in summary):
        mine = {s["model"]: s for s in summary if s["band"] == band}
        subject = mine.pop(GOAL_SUBJECT, None)
        if subject is None or not mine:
            continue
        best = max(mine.values(), key=lambda s: s["in_band_delta1_mean"])
        toughest = max(mine.values(), key=lambda s: s["worst_delta1_mean"])
        paired = [f[(GOAL_SUBJECT, band)]["in_band_delta1"] - f[(best["model"], band)]["in_band_delta1"]
                  for f in per_folder if (GOAL_SUBJECT, band) in f and (best["model"], band) in f]  # fmt: skip
        gap = subject["in_band_delta1_mean"] - best["in_band_delta1_mean"]
        lead = subject["worst_delta1_mean"] - toughest["worst_delta1_mean"]
        goal.append({
            "band": band, "subject_seeds": subject["seeds"], "subject_in_band_delta1": subject["in_band_delta1_mean"],
            "best_baseline": best["model"], "best_baseline_seeds": best["seeds"],
            "best_baseline_in_band_delta1": best["in_band_delta1_mean"], "in_band_gap": gap,
            "paired_in_band_gaps": paired,
            "in_band_within_margin": "yes" if gap >= -GOAL_IN_BAND_MARGIN else "no",
            "subject_worst_delta1": subject["worst_delta1_mean"], "toughest_baseline": toughest["model"],
            "toughest_baseline_worst_delta1": toughest["worst_delta1_mean"], "worst_lead": lead,
            "worst_above_every_baseline": "yes" if lead > 0 else "no",
        })  # fmt: skip
    return goal


def seeds_tables(summary: list[dict], goal: list[dict]) -> str:
    """seeds.md: per pair the mean (min–max) in-band and worst δ1 over seeds; per band the goal's verdicts."""

    def spread(s: dict, name: str) -> str:
        mean = f"{s[name + '_mean']:.3f}"
        return mean if s["seeds"] == 1 else f"{mean} ({s[name + '_min']:.3f}–{s[name + '_max']:.3f})"

    def signed(v: float) -> str:
        return f"{v:+.3f}".replace("-", "−")

    def row(cells: Sequence[str]) -> str:
        return "| " + " | ".join(cells) + " |"

    order = {band: i for i, band in enumerate(_xi_bands())}
    head = ["model", "band", "seeds", "in-band δ1, mean (min–max)", "worst δ1 over [0, 1], mean (min–max)"]
    lines = [row(head), "|" + "---|" * len(head)]
    for s in sorted(summary, key=lambda s: order.get(s["band"], len(order))):
        lines.append(row([LABELS.get(s["model"], s["model"]), s["band"], str(s["seeds"]),
                          spread(s, "in_band_delta1"), spread(s, "worst_delta1")]))  # fmt: skip
    if goal:
        head = ["band", f"{GOAL_SUBJECT} in band (seeds)", "best baseline in band (seeds)", "gap", "per-seed gaps",
                f"within {GOAL_IN_BAND_MARGIN:g}", f"{GOAL_SUBJECT} worst", "toughest baseline worst", "lead",
                "above every baseline"]  # fmt: skip
        lines += ["", row(head), "|" + "---|" * len(head)]
        for g in sorted(goal, key=lambda g: order.get(g["band"], len(order))):
            lines.append(row([
                g["band"], f"{g['subject_in_band_delta1']:.3f} ({g['subject_seeds']})",
                f"{g['best_baseline']} {g['best_baseline_in_band_delta1']:.3f} ({g['best_baseline_seeds']})",
                signed(g["in_band_gap"]), " ".join(map(signed, g["paired_in_band_gaps"])), g["in_band_within_margin"],
                f"{g['subject_worst_delta1']:.3f}",
                f"{g['toughest_baseline']} {g['toughest_baseline_worst_delta1']:.3f}", signed(g["worst_lead"]),
                g["worst_above_every_baseline"],
            ]))  # fmt: skip
    return "\n".join(lines) + "\n"


def _seed_labels(xi_rows: list[dict]) -> dict[str, str]:
    """Each model's legend label with its seed count over all bands ("cnn-unet (3 seeds)", or "(2-3 seeds)" where
    the bands differ), one label per model so that the shared legend lists it once."""
    counts: dict[str, set[int]] = {}
    for r in xi_rows:
        counts.setdefault(r["model"], set()).add(int(r["seeds"]))
    labels = {}
    for model, n in counts.items():
        lo, hi = min(n), max(n)
        labels[model] = f"{model} ({lo if lo == hi else f'{lo}-{hi}'} seed{'s' if hi > 1 else ''})"
    return labels


def plot_seeds(out: pathlib.Path, xi_rows: list[dict], floor: Sequence[dict] = ()) -> pathlib.Path:
    """seeds_delta1.png: per band, each model's mean δ1 over seeds against the test ξ, its min-max shaded; the
    image-blind floor (`floor`: floor.csv rows) dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bands = list(dict.fromkeys(r["band"] for r in xi_rows))
    models = list(dict.fromkeys(r["model"] for r in xi_rows))
    colours = model_colours(models)
    labels = _seed_labels(xi_rows)
    fig, axes = _xi_panels(plt, bands)
    for ax, band in zip(axes, bands, strict=True):
        for model in models:
            pts = sorted((r["xi"], r["delta1_mean"], r["delta1_min"], r["delta1_max"])
                         for r in xi_rows if r["band"] == band and r["model"] == model)  # fmt: skip
            if not pts:
                continue
            xs, mean, low, high = zip(*pts, strict=True)
            ax.plot(xs, mean, "o-", ms=3, color=colours[model], label=labels[model])
            ax.fill_between(xs, low, high, color=colours[model], alpha=0.2, lw=0)
        _finish_xi_panel(ax, band, floor, "per_pixel_mean_delta1")
    axes[0].set_ylabel("δ1, mean over seeds (min-max shaded)")
    return _save_with_legend(fig, axes, out / "seeds_delta1.png", plt)


def write_over_seeds(out: pathlib.Path, folders: Sequence[pathlib.Path], models=None, bands=None) -> list[dict]:
    """`over_seeds` written to out: seeds_xi.csv, seeds.csv, goal.csv, seeds.md and seeds_delta1.png; → the goal
    rows."""
    xi_rows, summary, goal = over_seeds(folders, models, bands)
    write_csv(out / "seeds_xi.csv", [_rounded(r) for r in xi_rows])
    write_csv(out / "seeds.csv", [_rounded(r) for r in summary])
    if goal:
        flat = [{**g, "paired_in_band_gaps": " ".join(f"{v:.4f}" for v in g["paired_in_band_gaps"])} for g in goal]
        write_csv(out / "goal.csv", [_rounded(r) for r in flat])
    (out / "seeds.md").write_text(seeds_tables(summary, goal))
    floors = [pathlib.Path(f) / "floor.csv" for f in folders if (pathlib.Path(f) / "floor.csv").is_file()]
    plot_seeds(out, xi_rows, _read(floors[0], ()) if floors else ())
    return goal


def main(argv: Sequence[str] | None = None) -> int:
    from darswin_jax.data.bands import TEST_XIS, XI_BANDS

    p = argparse.ArgumentParser(prog="python -m darswin_jax.experiments.zero_shot", description=__doc__.split("\n")[0])
    p.add_argument(
        "--models", nargs="+", default=None,
        help=f"model names (train.py --model; default {' '.join(DEFAULT_MODELS)}; with --over-seeds, every model)",
    )  # fmt: skip
    p.add_argument(
        "--bands", nargs="+", default=None, choices=list(XI_BANDS),
        help="training bands (default low medium high; with --over-seeds, every band)",
    )  # fmt: skip
    p.add_argument(
        "--preset", choices=PRESETS, default="cpu",
        help="cpu (built-in data, tiny, from scratch), cpu-pretrained (the same, every encoder pre-trained first) "
        "or paper",
    )  # fmt: skip
    p.add_argument("--data", default=None, help="a panorama folder for every run (train.py --data)")
    p.add_argument("--xi", nargs="+", type=float, default=list(TEST_XIS), help="test ξ (default the 21 sets)")
    p.add_argument(
        "--root", default=None,
        help="folder of the run folders (default runs/zero_shot; runs/zero_shot_<preset> for the other presets)",
    )  # fmt: skip
    p.add_argument(
        "--out", default="docs/results/zero_shot", help="tables and figures (default docs/results/zero_shot)"
    )
    p.add_argument("--train-args", default="", help="extra train.py flags for every run, one string (quoted)")
    p.add_argument("--eval-args", default="", help="extra evaluate.py flags for every run, one string (quoted)")
    p.add_argument(
        "--plot-only", action="store_true", help="only redraw the figures and table.md from the CSVs in --out"
    )
    p.add_argument(
        "--collect-only",
        action="store_true",
        help="tabulate and plot the pairs of --root already evaluated (while others still train); train nothing",
    )
    p.add_argument(
        "--pairs-from",
        metavar="DIR",
        help="an earlier output folder: its (model, band) pairs of --models x --bands that --root has not evaluated "
        "are tabulated and drawn beside --root's, from its zero_shot.csv and training.csv (and its floor.csv when "
        "--root has none): a variant of one model against baselines trained before, without retraining them",
    )
    p.add_argument(
        "--over-seeds", nargs="+", metavar="DIR",
        help="output folders (their zero_shot.csv), each holding pairs of one training seed (a seed's pairs may be "
        "spread over several folders): write the mean and spread over seeds of every pair and the goal's verdicts "
        "on the means to --out (seeds.md, seeds.csv, seeds_xi.csv, "
        "goal.csv, seeds_delta1.png); train nothing",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    try:
        if args.over_seeds:
            goal = write_over_seeds(out, [pathlib.Path(f) for f in args.over_seeds], args.models, args.bands)
            print((out / "seeds.md").read_text(), end="")
            print(f"wrote {out / 'seeds.md'} and {out / 'seeds_delta1.png'}" + (" with the goal" if goal else ""))
            return 0
        args.models = args.models or list(DEFAULT_MODELS)
        args.bands = args.bands or ["low", "medium", "high"]
        if not args.plot_only:
            from darswin_jax.models.io import MODELS

            unknown = [m for m in args.models if m not in MODELS]
            if unknown:
                raise ValueError(f"unknown model(s) {unknown}; choose from {sorted(MODELS)}")
            if any(not 0.0 <= x <= 1.0 for x in args.xi):
                raise ValueError(f"--xi values must lie in [0, 1], got {args.xi}")
            train_args = preset_args(args.preset) + (["--data", args.data] if args.data else [])
            train_args += shlex.split(args.train_args)
            default_root = "runs/zero_shot" if args.preset == "cpu" else f"runs/zero_shot_{args.preset}"
            root = pathlib.Path(args.root or default_root)
            if not args.collect_only:
                run_grid(args.models, args.bands, root, train_args, args.xi, shlex.split(args.eval_args),
                         progress=not args.no_progress)  # fmt: skip
            rows, floor = collect(root, args.models, args.bands, args.xi)
            pairs = dict.fromkeys((r["model"], r["band"]) for r in rows)
            curves = collect_curves(root, pairs)
            if args.pairs_from:
                more, more_curves, more_floor = pairs_from(pathlib.Path(args.pairs_from), pairs, args.models,
                                                           args.bands, args.xi)  # fmt: skip
                rows = _in_order(rows + more, args.models, args.bands)
                curves = _in_order(curves + more_curves, args.models, args.bands)
                floor = floor or more_floor
            if not rows:
                raise FileNotFoundError(f"no evaluated (model, band) pair of {args.models} x {args.bands} in {root}")
            if curves:
                write_csv(out / "training.csv", curves)
            for r in map(_rounded, write_tables(out, rows, floor)):
                print(
                    f"{r['model']:18s} {r['band']:8s} in-band δ1 {r['in_band_delta1']}  worst δ1 {r['worst_delta1']} "
                    f"(ξ = {r['worst_xi']})  out-of-band δ1 {r['out_of_band_delta1']}"
                )
        for path in [write_readable_table(out), *plot(out)]:
            print(f"wrote {path}")
    except (ValueError, FileNotFoundError) as err:
        print(f"zero_shot: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
