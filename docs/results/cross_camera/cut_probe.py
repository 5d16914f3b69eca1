"""Why a model loses on WoodScape FV: its lens, or its image circle cut above and below?

    python docs/results/cross_camera/cut_probe.py runs/cross_camera/MODEL-kitti360-02 [...] --root runs/cross_camera

For each run: δ1 on WoodScape FV's test split through its own lens and through the equivalent unified lens (the lens
part), then on KITTI-360 image_02's test split over all pixels, over the pixels WoodScape's sensor keeps, and with
the pixels it cuts blacked out in the input as WoodScape's are (the cut part).
"""

import argparse
import pathlib

import jax
import numpy as np

from darswin_jax import data
from darswin_jax.data.fisheye_folders import native_batches
from darswin_jax.lens import DEFAULT_FOV_DEG
from darswin_jax.lens_fit import equivalent_xi
from darswin_jax.models.io import load_run
from darswin_jax.train.inference import Predictor, data_mesh, evaluate_batches


def batches(folder: pathlib.Path) -> tuple[object, list[dict]]:
    source = data.open_source(str(folder), progress=False)
    return source, [b for g in native_batches(source, "test", size=64, fov_deg=DEFAULT_FOV_DEG).values() for b in g]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--root", default="runs/cross_camera")
    args = p.parse_args()
    root = pathlib.Path(args.root)
    ws_source, ws = batches(root / "data" / "woodscape-fv")
    _, kitti = batches(root / "data" / "kitti360-02")
    xi = float(equivalent_xi(ws_source.camera(int(ws[0]["index"][0])).lens, DEFAULT_FOV_DEG))
    t = np.linspace(-1.0, 1.0, 64)
    inside = np.hypot(t[:, None], t[None, :]) <= 1.0
    cut = inside & ~np.any(np.concatenate([b["mask"] for b in ws]), axis=0)  # never valid in WoodScape's view
    print(f"WoodScape FV: equivalent unified xi {xi:.4f}; its sensor cuts {cut.sum() / inside.sum():.1%} of the circle")
    for run in args.runs:
        model, config, spec, _ = load_run(run)
        predictor = Predictor(model, spec.model, config, mesh=data_mesh(jax.local_devices()))
        uni = [{**b, "xi": np.full(len(b["image"]), xi, np.float32)} for b in ws]
        kept = [{**b, "mask": b["mask"] & ~cut} for b in kitti]
        black = []
        for b in kept:
            image = b["image"].copy()
            image[:, cut] = image[:, ~inside].mean(axis=(0, 1))  # the normalised black outside the circle
            black.append({**b, "image": image})
        scores = {
            "woodscape own lens": evaluate_batches(predictor, ws)["delta1"],
            "woodscape equivalent unified lens": evaluate_batches(predictor, uni)["delta1"],
            "kitti360-02 all pixels": evaluate_batches(predictor, kitti)["delta1"],
            "kitti360-02 WoodScape's pixels": evaluate_batches(predictor, kept)["delta1"],
            "kitti360-02 WoodScape's cut blacked out": evaluate_batches(predictor, black)["delta1"],
        }
        print(pathlib.Path(run).name + ": " + ", ".join(f"{k} {v:.3f}" for k, v in scores.items()), flush=True)


if __name__ == "__main__":
    main()
