"""The exported model against the JAX model on the 21 built-in test sets (ξ = 0, 0.05, ..., 1, evaluate.py's own
sets): the largest absolute depth difference per ξ of one lens-input ONNX graph (onnxruntime, CPU), one lens-input
StableHLO module (reloaded with `jax.export.deserialize`) and, at ξ = 0.6, a baked-lens ONNX graph.

    python benchmarks/export_test_sets.py RUN             # a finished depth run
    python benchmarks/export_test_sets.py                 # a fresh default model (seed 0) in a temporary run

Prints one line per ξ and a JSON summary; the issue's bound is 1e-4 m.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from darswin_jax import data, export  # noqa: E402
from darswin_jax.data.bands import TEST_XIS  # noqa: E402
from darswin_jax.lens import UnifiedLens  # noqa: E402
from darswin_jax.models.io import load_run  # noqa: E402
from darswin_jax.rundir import load_run_config, resolve_workdir  # noqa: E402
from darswin_jax.train.evaluate import benchmark_render_options  # noqa: E402
from darswin_jax.train.inference import Predictor  # noqa: E402
from darswin_jax.train.predict import lens_table  # noqa: E402

BATCH = 8


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="?", default=None, help="a finished depth run (default: a fresh default model)")
    args = p.parse_args(argv)
    import onnxruntime

    with tempfile.TemporaryDirectory(prefix="export-check-") as tmp:
        tmp = pathlib.Path(tmp)
        if args.run is None:
            sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
            from bench_inference import _run_folder

            run_dir = _run_folder(tmp / "run", "default")
        else:
            run_dir = resolve_workdir(args.run)
        rc = load_run_config(run_dir)
        meta = export.export_run(run_dir, fmt="onnx", out=tmp / "m.onnx", lens_input="unified")
        export.export_run(run_dir, fmt="stablehlo", out=tmp / "m.shlo", lens_input="unified")
        export.export_run(run_dir, fmt="onnx", out=tmp / "b.onnx", lens="unified:0.6")
        onnx_in = onnxruntime.InferenceSession(str(tmp / "m.onnx"), providers=["CPUExecutionProvider"])
        onnx_baked = onnxruntime.InferenceSession(str(tmp / "b.onnx"), providers=["CPUExecutionProvider"])
        shlo = jax.export.deserialize((tmp / "m.shlo").read_bytes())
        model, config, _, step = load_run(run_dir)
        predictor = Predictor(model, rc.model, config, predict_batch=BATCH)
        source = data.open_source(rc.data, **{"progress": False, **rc.data_options})
        rows = []
        print(f"{rc.model} ({rc.config}) step {step}, {'a fresh model' if args.run is None else run_dir}")
        print("   xi  images  onnx(lens input)  stablehlo(lens input)  onnx(baked 0.6)")
        for xi in TEST_XIS:
            test = data.test_set(source, xi, **benchmark_render_options(rc))
            images = np.asarray(test["image"], np.float32)
            xis = np.full(len(images), xi, np.float32)
            want = predictor.predict(images, xis)
            names = [i.name for i in onnx_in.get_inputs()]
            table = lens_table(meta, UnifiedLens(xis)) if "table" in names else None
            feeds = {"image": images, "xi": xis, **({"table": table} if table is not None else {})}
            d_onnx = float(np.abs(onnx_in.run(["depth"], feeds)[0] - want).max())
            d_shlo = float(np.abs(np.asarray(shlo.call(*feeds.values())) - want).max())
            d_baked = None
            if abs(xi - 0.6) < 1e-9:
                d_baked = float(np.abs(onnx_baked.run(["depth"], {"image": images})[0] - want).max())
            rows.append({"xi": xi, "images": len(images), "onnx": d_onnx, "stablehlo": d_shlo, "onnx_baked": d_baked})
            baked = f"{d_baked:.2e}" if d_baked is not None else "-"
            print(f"  {xi:.2f}  {len(images):6d}  {d_onnx:16.2e}  {d_shlo:21.2e}  {baked:>15}", flush=True)
    summary = {
        "max_abs_diff_m": {k: max(r[k] for r in rows if r[k] is not None) for k in ("onnx", "stablehlo", "onnx_baked")},
        "images": sum(r["images"] for r in rows),
        "bound_m": 1e-4,
    }
    print(json.dumps(summary))
    return 0 if max(summary["max_abs_diff_m"].values()) <= 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
