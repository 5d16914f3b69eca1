"""Start-up time of a command: loading a trained run (predict.py, evaluate.py) and initialising a model (train.py),
each beside the way it replaced.

- load: `models.io.load_run` (the model built abstractly with `nnx.eval_shape`, the checkpoint restored into it)
  against the eager way (the model initialised at random, one draw per parameter shape, then overwritten by the
  checkpoint).
- init: `models.io.build_model` (the initialisers draw at power-of-two sizes, `models.layers._drawn`) against
  drawing each parameter shape itself, which compiles one small program per shape. Both give the same numbers.

    python benchmarks/bench_startup.py                    # the default and the paper configs, 5 fresh processes each
    python benchmarks/bench_startup.py --configs default --repeats 3

Each timing is one fresh Python process (no compilation cache, XLA's default flags, as a user's command runs), the
two ways alternating process by process so that a load change on a shared machine hits both. The model is fresh
(seed 0, written as a one-step run folder): loading does not depend on the weights. Prints one JSON object per
config and a Markdown table of medians.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# argv: mode, run folder. Prints the seconds the load or initialisation took, after the imports.
LOAD = """
import pathlib, sys, time
import jax
from flax import nnx
from darswin_jax.checkpoint import Checkpointer
from darswin_jax.models import layers
from darswin_jax.models.io import build_model, load_run
from darswin_jax.rundir import checkpoint_dir, load_run_config

mode, path = sys.argv[1], pathlib.Path(sys.argv[2])
if mode in ("per_shape", "eager"):  # the initialisers as they were: one draw per parameter shape
    layers._drawn = lambda draw, key, shape: draw(key, shape)
t = time.perf_counter()
if mode == "abstract":
    model = load_run(path)[0]
else:
    run = load_run_config(path)
    model, _ = build_model(run.model, run.config, run.overrides, seed=run.seed)
if mode == "eager":  # the old load_run: the random model overwritten by the checkpoint
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(path), read_only=True) as ck:
        restored, _ = ck.restore({"model": {"params": params, "rest": rest}})
    model = nnx.merge(graphdef, restored["model"]["params"], restored["model"]["rest"])
jax.block_until_ready(nnx.state(model))
print("SECONDS", time.perf_counter() - t)
"""


def _run_folder(root: pathlib.Path, config: str) -> pathlib.Path:
    from darswin_jax.models.io import build_model, save_model

    return save_model(build_model("darswin-unet", config, {}, seed=0)[0], root, base=config, step=1)


def _start_seconds(mode: str, run: pathlib.Path) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run([sys.executable, "-c", LOAD, mode, str(run)], env=env, capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("SECONDS ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"the {mode} start failed:\n{proc.stderr[-2000:]}")
    return float(lines[-1].split()[1])


# (new, old) per measurement.
PAIRS = {"load": ("abstract", "eager"), "init": ("bucketed", "per_shape")}


def bench(config: str, repeats: int, work: pathlib.Path) -> dict:
    run = _run_folder(work / config, config)
    times: dict[str, list[float]] = {mode: [] for pair in PAIRS.values() for mode in pair}
    for i in range(repeats):
        for pair in PAIRS.values():
            for mode in pair if i % 2 == 0 else pair[::-1]:
                times[mode].append(_start_seconds(mode, run))
                print(f"  {config} {mode}: {times[mode][-1]:.2f} s", file=sys.stderr, flush=True)
    out = {"config": config, "repeats": repeats}
    for mode, values in times.items():
        out[f"{mode}_s"] = statistics.median(values)
        out[f"{mode}_all_s"] = [round(v, 3) for v in values]
    for new, old in PAIRS.values():
        out[f"{old}_over_{new}"] = out[f"{old}_s"] / out[f"{new}_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["default", "paper"])
    p.add_argument("--repeats", type=int, default=5, help="fresh processes per way and config")
    args = p.parse_args()
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        for config in args.configs:
            row = bench(config, args.repeats, pathlib.Path(tmp))
            print(json.dumps(row), flush=True)
            rows.append(row)
    print("\n| config | step | now, s | before, s | ratio |\n|---|---|---|---|---|")
    for r in rows:
        for step, (new, old) in PAIRS.items():
            now, before, ratio = r[f"{new}_s"], r[f"{old}_s"], r[f"{old}_over_{new}"]
            print(f"| {r['config']} | {step} ({new} / {old}) | {now:.2f} | {before:.2f} | {ratio:.1f}× |")


if __name__ == "__main__":
    main()
