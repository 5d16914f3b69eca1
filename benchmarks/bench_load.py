"""Time to load a trained run, as predict.py and evaluate.py do at start-up: `models.io.load_run` (the model built
abstractly with `nnx.eval_shape`, the checkpoint restored into it) beside the eager way (the model initialised at
random, every parameter shape compiling its own small random program, then overwritten by the checkpoint).

    python benchmarks/bench_load.py                       # the default and the paper configs, 5 fresh processes each
    python benchmarks/bench_load.py --configs default --repeats 3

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

# argv: mode ("abstract" or "eager"), run folder. Prints the seconds the load took, after the imports.
LOAD = """
import pathlib, sys, time
import jax
from flax import nnx
from darswin_jax.checkpoint import Checkpointer
from darswin_jax.models.io import build_model, load_run
from darswin_jax.rundir import checkpoint_dir, load_run_config

mode, path = sys.argv[1], pathlib.Path(sys.argv[2])
t = time.perf_counter()
if mode == "abstract":
    model = load_run(path)[0]
else:
    run = load_run_config(path)
    model, _ = build_model(run.model, run.config, run.overrides, seed=run.seed)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(path), read_only=True) as ck:
        restored, _ = ck.restore({"model": {"params": params, "rest": rest}})
    model = nnx.merge(graphdef, restored["model"]["params"], restored["model"]["rest"])
jax.block_until_ready(nnx.state(model))
print("SECONDS", time.perf_counter() - t)
"""


def _run_folder(root: pathlib.Path, config: str) -> pathlib.Path:
    from flax import nnx

    from darswin_jax.checkpoint import Checkpointer
    from darswin_jax.models.io import build_model
    from darswin_jax.rundir import RunConfig, checkpoint_dir

    model, _ = build_model("darswin-unet", config, {}, seed=0)
    root.mkdir(parents=True)
    run = RunConfig(xi_range=(0.5, 0.7), model="darswin-unet", config=config, steps=1)
    (root / "run.json").write_text(json.dumps(run.to_json()))
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(root)) as ck:
        ck.save(1, {"model": {"params": params, "rest": rest}}, {"step": 1})
    return root


def _load_seconds(mode: str, run: pathlib.Path) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run([sys.executable, "-c", LOAD, mode, str(run)], env=env, capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("SECONDS ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"the {mode} load failed:\n{proc.stderr[-2000:]}")
    return float(lines[-1].split()[1])


def bench(config: str, repeats: int, work: pathlib.Path) -> dict:
    run = _run_folder(work / config, config)
    times: dict[str, list[float]] = {"abstract": [], "eager": []}
    for i in range(repeats):
        for mode in ("abstract", "eager") if i % 2 == 0 else ("eager", "abstract"):
            times[mode].append(_load_seconds(mode, run))
            print(f"  {config} {mode}: {times[mode][-1]:.2f} s", file=sys.stderr, flush=True)
    out = {"config": config, "repeats": repeats}
    for mode, values in times.items():
        out[f"{mode}_s"] = statistics.median(values)
        out[f"{mode}_all_s"] = [round(v, 3) for v in values]
    out["eager_over_abstract"] = out["eager_s"] / out["abstract_s"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["default", "paper"])
    p.add_argument("--repeats", type=int, default=5, help="fresh processes per way and config")
    args = p.parse_args()
    if args.repeats < 1:
        p.error(f"--repeats must be >= 1, got {args.repeats}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        for config in args.configs:
            row = bench(config, args.repeats, pathlib.Path(tmp))
            print(json.dumps(row), flush=True)
            rows.append(row)
    print("\n| config | load_run (abstract), s | eager init + restore, s | ratio |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['config']} | {r['abstract_s']:.2f} | {r['eager_s']:.2f} | {r['eager_over_abstract']:.1f}× |")


if __name__ == "__main__":
    main()
