"""Parameters and training speed of the baselines (docs/model.md#baselines) beside DarSwin-Unet: one JSON line each.

    python benchmarks/bench_baselines.py        # every model at its CPU config (DarSwin-Unet: default), batch 16
    python benchmarks/bench_baselines.py --models cnn-unet swin-unet --repeats 10
    python benchmarks/bench_baselines.py --models darswin-unet cnn-unet --set radius_cuts=32   # + a variant row

Each model is trained as train.py trains it (`train.loop.Trainer`: the jitted, donated train step with the quick
recipe's AdamW, `train.recipes.DEFAULT`; DarSwin-Unet as its `default` config) on one fixed batch of built-in fisheyes.
`--set FIELD=VALUE` (train.py's) adds a row for DarSwin-Unet with those fields overridden too, timed in the same
process as the rest, so the two rows' step times compare side by side.
Keys: model, config, overrides (the --set fields, on a variant row only), params, compile_s (the train step),
step_ms (median wall time of a step), step_cpu_ms (its process CPU time, all threads: less disturbed by other jobs
on a shared machine), images_per_s (batch / median step).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from darswin_jax import data  # noqa: E402
from darswin_jax.models.io import (  # noqa: E402
    MODELS,
    build_model,
    model_config,  # noqa: E402
)
from darswin_jax.train.cli import parse_overrides  # noqa: E402
from darswin_jax.train.loop import Trainer  # noqa: E402
from darswin_jax.train.recipes import recipe_for  # noqa: E402


def bench(name: str, config: str, batch: dict, *, repeats: int, overrides: dict | None = None) -> dict:
    recipe = recipe_for(name, config)
    model, model_config = build_model(name, recipe.config, dict(overrides or {}), seed=0)
    trainer = Trainer(model, name, model_config, max_steps=10_000, base_lr=recipe.lr, optimizer=recipe.optimizer)
    t = time.perf_counter()
    jax.block_until_ready(trainer.step(batch))  # compiles
    compile_s = time.perf_counter() - t
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(trainer.step(batch))
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    step_ms = statistics.median(wall)
    return {
        "model": name,
        "config": recipe.config,
        **({"overrides": overrides} if overrides else {}),
        "params": trainer.num_params(),
        "compile_s": round(compile_s, 1),
        "step_ms": round(step_ms, 1),
        "step_cpu_ms": round(statistics.median(cpu), 1),
        "images_per_s": round(len(batch["image"]) * 1e3 / step_ms, 2),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument(
        "--config",
        default=None,
        help="model config (default: as train.py: default for DarSwin-Unet, tiny for a baseline)",
    )
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="also time DarSwin-Unet with this config field overridden (repeatable; train.py's --set)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:  # a bad field fails here, before any model is timed
        overrides = parse_overrides(args.set)
        if overrides:
            model_config("darswin-unet", recipe_for("darswin-unet", args.config).config, overrides)
    except ValueError as err:
        parser.error(str(err))
    source = data.open_source(None, count=40)
    with data.Loader(
        source, split="train", batch_size=args.batch_size, xi_range=(0.5, 0.7), seed=0, render_size=64
    ) as loader:
        batch = next(iter(loader))
    for name in args.models:
        print(json.dumps(bench(name, args.config, batch, repeats=args.repeats)), flush=True)
    if overrides:
        row = bench("darswin-unet", args.config, batch, repeats=args.repeats, overrides=overrides)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
