"""Inference speed of an exported model against the JAX model, on this machine: milliseconds per image at batch 1
and 8, JAX jit (`train.inference.Predictor`) beside ONNX Runtime (CPU) on the ONNX export of the same weights, with
the artefact sizes and the largest depth difference seen. Prints one JSON object per config and a Markdown table.

    python benchmarks/bench_inference.py                          # the default and the paper configs
    python benchmarks/bench_inference.py --configs default --repeats 20

Each model is fresh (seed 0: speed does not depend on the weights), written as a one-step run folder and exported
with a baked lens (unified:0.6), as a deployment would ship it. Timings are medians of --repeats calls after two
warm-up calls, JAX and ONNX Runtime alternating call by call so that a load change on a shared machine hits both.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from flax import nnx  # noqa: E402

from darswin_jax import export  # noqa: E402
from darswin_jax.checkpoint import Checkpointer  # noqa: E402
from darswin_jax.models.io import build_model, load_run  # noqa: E402
from darswin_jax.rundir import RunConfig, checkpoint_dir  # noqa: E402
from darswin_jax.train.inference import Predictor  # noqa: E402

LENS = "unified:0.6"


def _run_folder(root: pathlib.Path, config: str) -> pathlib.Path:
    model, _ = build_model("darswin-unet", config, {}, seed=0)
    root.mkdir(parents=True)
    run = RunConfig(xi_range=(0.5, 0.7), model="darswin-unet", config=config, steps=1)
    (root / "run.json").write_text(json.dumps(run.to_json()))
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(root)) as ck:
        ck.save(1, {"model": {"params": params, "rest": rest}}, {"step": 1})
    return root


def bench(config: str, repeats: int, work: pathlib.Path) -> dict:
    import onnxruntime

    run = _run_folder(work / config, config)
    t0 = time.perf_counter()
    onnx_meta = export.export_run(run, fmt="onnx", out=work / f"{config}.onnx", lens=LENS)
    export_s = time.perf_counter() - t0
    shlo_meta = export.export_run(run, fmt="stablehlo", out=work / f"{config}.shlo", lens=LENS)
    model, cfg, rc, _ = load_run(run)
    session = onnxruntime.InferenceSession(str(work / f"{config}.onnx"), providers=["CPUExecutionProvider"])
    out = {
        "config": config,
        "params": int(sum(x.size for x in __import__("jax").tree.leaves(nnx.state(model, nnx.Param)))),
        "onnx_mib": onnx_meta["bytes"] / 2**20,
        "stablehlo_mib": shlo_meta["bytes"] / 2**20,
        "onnx_export_s": export_s,
    }
    diff = 0.0
    for b in (1, 8):
        predictor = Predictor(model, rc.model, cfg, predict_batch=b)
        images = np.random.default_rng(b).normal(size=(b, 64, 64, 3)).astype(np.float32)
        xi = np.full(b, 0.6, np.float32)
        times = {"jax": [], "ort": []}
        for i in range(repeats + 2):
            t = time.perf_counter()
            want = predictor.predict(images, xi)
            t_jax = time.perf_counter() - t
            t = time.perf_counter()
            got = session.run(["depth"], {"image": images})[0]
            t_ort = time.perf_counter() - t
            if i >= 2:  # after the warm-up (compilation, first allocations)
                times["jax"].append(t_jax)
                times["ort"].append(t_ort)
        diff = max(diff, float(np.abs(got - want).max()))
        for k, v in times.items():
            out[f"{k}_b{b}_ms_per_image"] = 1000 * statistics.median(v) / b
    out["max_abs_diff_m"] = diff
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["default", "paper"])
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-inference-") as tmp:
        for config in args.configs:
            rows.append(bench(config, args.repeats, pathlib.Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    print()
    head = ["config", "params", "batch", "JAX jit ms/image", "ONNX Runtime ms/image", "ONNX MiB", "StableHLO MiB"]
    print("| " + " | ".join([*head, "max diff m"]) + " |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        for b in (1, 8):
            print(
                f"| {r['config']} | {r['params'] / 1e6:.2f} M | {b} | {r[f'jax_b{b}_ms_per_image']:.2f} | "
                f"{r[f'ort_b{b}_ms_per_image']:.2f} | {r['onnx_mib']:.1f} | {r['stablehlo_mib']:.1f} | "
                f"{r['max_abs_diff_m']:.1e} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
