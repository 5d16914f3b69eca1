"""The scenes experiment per scene factor: each run's per-image δ1 on the random style's test split at ξ = 0.6,
grouped by what each test scene drew (its room type, its lighting, whether a photograph textures it, the camera's
tilt and height), beside the image-blind per-image median constant on the same images.

    python docs/results/scenes/factors.py RUNS --out docs/results/scenes

Reads RUNS/<run> for the runs named below that exist (their last checkpoint) and writes factors.csv and factors.md:
one row per run x factor value, with the number of test images, the mean metric δ1, the mean median-scaled δ1, and
the floor's δ1 (each image's depth predicted as its own median depth: what a model that reads only the scale scores
after median scaling).
"""

import collections

import numpy as np
from table import runs_and_out, write_table  # this folder's table.py (a script's own folder is on its path)

from darswin_jax import data, metrics
from darswin_jax.data import scenes
from darswin_jax.data.floor import per_image_median
from darswin_jax.models.io import load_run
from darswin_jax.train.evaluate import benchmark_render_options, scene_options
from darswin_jax.train.inference import Predictor, data_mesh

RUNS = ("default-random", "default-random-seed1", "default-random-point", "default-random-level", "default-classic")
XI = 0.6


def _bin(x: float, edges: tuple[float, float], unit: str) -> str:
    lo, hi = edges
    return f"< {lo:g} {unit}" if x < lo else (f"{lo:g}-{hi:g} {unit}" if x < hi else f">= {hi:g} {unit}")


def _factor_values(f: dict) -> dict[str, str]:
    photo = bool(set(f["textures"]) & set(scenes.PHOTOS["train"]))
    tilt = max(abs(f["pitch_deg"]), abs(f["roll_deg"]))  # the camera's larger tilt off level
    return {
        "room": f["room"],
        "lighting": f["lighting"],
        "photograph": "yes" if photo else "no",
        "camera tilt": _bin(tilt, (8.0, 16.0), "deg"),
        "camera height": _bin(f["camera_height_m"], (0.9, 1.8), "m"),  # the classic style's heights: 0.9-1.8 m
    }


def main() -> None:
    root, out = runs_and_out()
    table = []
    for name in RUNS:
        if not (root / name / "run.json").exists():
            continue
        model, config, run, _ = load_run(root / name)
        source = data.open_source(None, **{**scene_options(run, None, "random"), "progress": False})  # evaluate's
        test = data.test_set(source, XI, **benchmark_render_options(run))
        predictor = Predictor(model, run.model, config, mesh=data_mesh())
        pred = predictor.predict(test["image"], test["xi"])
        per = metrics.depth_metrics(pred, test["depth"], test["mask"])
        med = metrics.depth_metrics(pred, test["depth"], test["mask"], scale="median")
        # The floor: each image's own median depth everywhere (median scaling leaves it as it is).
        floor = metrics.depth_metrics(per_image_median(test["depth"], test["mask"]), test["depth"], test["mask"])
        groups = collections.defaultdict(list)
        for k, index in enumerate(test["index"]):
            for factor, value in _factor_values(source.factors(int(index))).items():
                groups[(factor, value)].append(k)
            groups[("all", "all")].append(k)
        for (factor, value), ks in sorted(groups.items()):
            table.append(
                {
                    "run": name,
                    "factor": factor,
                    "value": value,
                    "images": len(ks),
                    "delta1": round(float(np.mean(np.asarray(per["delta1"])[ks])), 3),
                    "delta1_med": round(float(np.mean(np.asarray(med["delta1"])[ks])), 3),
                    "floor_image_median_delta1": round(float(np.mean(np.asarray(floor["delta1"])[ks])), 3),
                }
            )
        print(name, "done", flush=True)
    head = ("run", "factor", "value", "test images", "δ1", "δ1 median-scaled", "floor: image median")
    write_table(out, "factors", table, head)


if __name__ == "__main__":
    main()
