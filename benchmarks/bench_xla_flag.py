"""Does XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=-reduce matter for the model? Prints one JSON object.

    python benchmarks/bench_xla_flag.py                    # the tiny config, batch 8, 7 repeats per setting
    python benchmarks/bench_xla_flag.py --config small --batch 4 --repeats 5

Runs the same measurement in two fresh processes (the flag only takes effect before JAX starts its backend):
without the flag and with it. Each times the compiled training step (forward, SILog loss, backward, SGD update,
train mode) and the compiled eval-mode forward (`Predictor.predict`) of the named config after a warm-up, and
reports the medians in ms; `ratio` is without / with (> 1: the flag makes it faster). See
docs/performance.md#slow-reduce-fusion.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"

CHILD = r"""
import json, sys, time
import numpy as np
from darswin_jax.train.inference import Predictor
from darswin_jax.train.loop import Trainer
from darswin_jax.models.io import build_model

config_name, batch, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
model, config = build_model("darswin-unet", config_name, {}, seed=0)
s = config.image_size
data = {
    "image": rng.normal(size=(batch, s, s, 3)).astype(np.float32),
    "depth": rng.uniform(0.5, 8.0, size=(batch, s, s)).astype(np.float32),
    "mask": np.ones((batch, s, s), bool),
    "xi": rng.uniform(0.0, 1.0, size=batch).astype(np.float32),
}
trainer = Trainer(model, "darswin-unet", config, max_steps=10 * repeats + 10)


def median_ms(fn):
    fn()  # compile and warm up
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


step_ms = median_ms(lambda: trainer.step(data).block_until_ready())
model, config = build_model("darswin-unet", config_name, {}, seed=0)
predictor = Predictor(model, "darswin-unet", config, predict_batch=batch)
forward_ms = median_ms(lambda: predictor.predict(data["image"], data["xi"]))
print(json.dumps({"train_step_ms": round(step_ms, 2), "forward_ms": round(forward_ms, 2)}))
"""


def _run(with_flag: bool, args: argparse.Namespace) -> dict:
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f != FLAG]
    if with_flag:
        flags.append(FLAG)
    env["XLA_FLAGS"] = " ".join(flags)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, args.config, str(args.batch), str(args.repeats)],
        env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="tiny")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    without, with_ = _run(False, args), _run(True, args)
    result = {"config": args.config, "batch": args.batch, "repeats": args.repeats, "without_flag": without,
              "with_flag": with_}  # fmt: skip
    result["ratio"] = {k: round(without[k] / with_[k], 3) for k in without}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
