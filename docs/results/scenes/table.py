"""The scenes experiment's table: each run × test style at the in-band ξ = 0.6 and over the five test ξ.

    python docs/results/scenes/table.py RUNS --out docs/results/scenes

Reads RUNS/<run>/eval-<style>/metrics.csv and floor.csv (evaluate.py --scenes STYLE; a run's own style may be in its
eval/; eval-<style>-levelled/ from evaluate.py --scenes STYLE --level) and writes table.csv and
table.md: metric δ1 and AbsRel, median-scaled δ1 (delta1_med), and the per-image median constant's δ1 (the
scale-aware floor) beside them; and copies each run's scores into <out>/<run>/.
"""

import argparse
import csv
import pathlib
import shutil

RUNS = {  # folder → (model, trained on)
    "default-random": ("default (DarSwin-Unet)", "random"),
    "default-random-seed1": ("default (DarSwin-Unet), seed 1", "random"),
    "default-random-3000": ("default (DarSwin-Unet), 3000 steps", "random"),  # twice the recipe's depth steps
    "default-random-3000-seed1": ("default (DarSwin-Unet), 3000 steps, seed 1", "random"),
    "default-random-6000": ("default (DarSwin-Unet), 6000 steps", "random"),  # four times the recipe's
    # twice the panoramas: scored on the test splits of 600 panoramas (90 scenes per style, not the others' 45)
    "default-random-600pano-3000": ("default (DarSwin-Unet), 600 panoramas, 3000 steps", "random"),
    "default-classic": ("default (DarSwin-Unet)", "classic"),
    "cnn-random": ("CNN U-Net", "random"),
    "cnn-classic": ("CNN U-Net", "classic"),
    # One-factor variants of the random style (docs/data.md#built-in-scenes), scored on random's split too.
    "default-random-point": ("default (DarSwin-Unet)", "random-point"),
    "default-random-level": ("default (DarSwin-Unet)", "random-level"),
    "default-random-level-seed1": ("default (DarSwin-Unet), seed 1", "random-level"),
    # Trained with the levelled views' missing crescent (--augment flip-crescent), from the shipped pre-training.
    "default-classic-crescent": ("default (DarSwin-Unet), flip-crescent", "classic"),
    # The same pair at seed 1 (its own pre-training, which both share).
    "default-classic-seed1": ("default (DarSwin-Unet), seed 1", "classic"),
    "default-classic-crescent-seed1": ("default (DarSwin-Unet), flip-crescent, seed 1", "classic"),
}
# heldout-level: the held-out scenes through a level camera (the held-out gap without the camera's tilt);
# <style>-levelled: that style's tilted images levelled by each scene's recorded tilt (evaluate.py --level).
STYLES = ("random", "random-levelled", "heldout", "heldout-levelled", "heldout-level", "classic")
IN_BAND = 0.6
XIS = (0.0, 0.3, 0.6, 0.9, 1.0)  # the five test ξ every run is scored at


def _rows(path: pathlib.Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def runs_and_out() -> tuple[pathlib.Path, pathlib.Path]:
    """The command line of this folder's scripts: RUNS --out OUT."""
    p = argparse.ArgumentParser()
    p.add_argument("runs")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    return pathlib.Path(args.runs), pathlib.Path(args.out)


def main() -> None:
    root, out = runs_and_out()
    table = []
    for run, (model, trained) in RUNS.items():
        for style in STYLES if trained in STYLES else (trained, *STYLES):
            folder = root / run / f"eval-{style}"
            if not (folder / "metrics.csv").exists() and style == trained:  # its own style: plain evaluate.py
                folder = root / run / "eval"
            if not (folder / "metrics.csv").exists():
                continue
            dest = out / run / f"eval-{style}"
            dest.mkdir(parents=True, exist_ok=True)
            # the levelled scores' metrics.json holds each ξ's level_coverage (the fraction of valid pixels kept)
            for name in ("metrics.csv", "floor.csv", *(("metrics.json",) if style.endswith("-levelled") else ())):
                if (folder / name).exists():
                    shutil.copy(folder / name, dest / name)
            rows = [r for r in _rows(folder / "metrics.csv") if any(abs(float(r["xi"]) - x) < 1e-9 for x in XIS)]
            floor = {float(r["xi"]): r for r in _rows(folder / "floor.csv")} if (folder / "floor.csv").exists() else {}
            band = next(r for r in rows if abs(float(r["xi"]) - IN_BAND) < 1e-9)

            def mean(key, rows=rows):
                return sum(float(r[key]) for r in rows) / len(rows)

            table.append(
                {
                    "model": model,
                    "trained_on": trained,
                    "tested_on": style,
                    "delta1_0.6": round(float(band["delta1"]), 3),
                    "abs_rel_0.6": round(float(band["abs_rel"]), 3),
                    "delta1_med_0.6": round(float(band["delta1_med"]), 3),
                    "floor_constant_delta1_0.6": round(float(floor[IN_BAND]["constant_delta1"]), 3) if floor else "",
                    "floor_image_median_delta1_0.6": (
                        round(float(floor[IN_BAND]["per_image_median_delta1"]), 3) if floor else ""
                    ),
                    "delta1_mean_5xi": round(mean("delta1"), 3),
                    "delta1_med_mean_5xi": round(mean("delta1_med"), 3),
                }
            )
    head = (
        "model",
        "trained on",
        "tested on",
        "δ1 (ξ 0.6)",
        "AbsRel",
        "δ1 median-scaled",
        "floor: constant",
        "floor: image median",
        "δ1 mean of 5 ξ",
        "δ1 med. mean of 5 ξ",
    )
    write_table(out, "table", table, head)


def write_table(out: pathlib.Path, stem: str, table: list[dict], head: tuple[str, ...]) -> None:
    """<out>/<stem>.csv (the rows' keys as its header) and <stem>.md (a Markdown table under `head`); printed."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{stem}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, list(table[0]))
        writer.writeheader()
        writer.writerows(table)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(v) for v in row.values()) + " |" for row in table]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
