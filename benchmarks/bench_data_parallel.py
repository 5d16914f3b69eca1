"""Data-parallel training step on several devices: prints one JSON object of medians.

The default model's configuration at two stages (embed 96, batch 4 of 64 px, random inputs), one AdamW step, on
one device and on all the devices of this JAX process, each measured after its compilation. On a CPU, simulate
devices with XLA's flag (the count must be set before JAX starts):

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/bench_data_parallel.py

Output: devices, step_ms_1 (one device), step_ms_n (all devices), ratio (n / 1), compile_s_n. On a CPU the n-device
step runs the same work split over shards that share the host's cores, so a ratio near 1 (not 1/n) is what a
partitioning without a defect gives.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from darswin_jax.models.io import build_model  # noqa: E402
from darswin_jax.train.inference import data_mesh  # noqa: E402
from darswin_jax.train.loop import Trainer, _train_step  # noqa: E402


def _batch(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    xi = rng.uniform(0.5, 0.7, batch).astype(np.float32)
    return {
        "image": rng.normal(size=(batch, 64, 64, 3)).astype(np.float32),
        "depth": rng.uniform(0.5, 7.5, (batch, 64, 64)).astype(np.float32),
        "mask": rng.uniform(size=(batch, 64, 64)) < 0.9,
        "xi": xi,
    }


def _time(trainer: Trainer, batch: dict, repeats: int) -> tuple[float, float]:
    sharded = trainer.shard(batch)
    t = time.perf_counter()
    compiled = _train_step.lower(trainer.params, trainer.rest, trainer.opt_state, sharded, spec=trainer.spec).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        trainer.params, trainer.rest, trainer.opt_state, loss = compiled(
            trainer.params, trainer.rest, trainer.opt_state, trainer.shard(batch)
        )
        float(loss)
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times), compile_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per mesh (the median is reported)")
    args = parser.parse_args()
    devices = jax.devices()
    if args.batch_size % len(devices):
        parser.error(f"--batch-size {args.batch_size} must be a multiple of the {len(devices)} devices")
    batch = _batch(args.batch_size)
    out = {"devices": len(devices), "platform": devices[0].platform, "batch_size": args.batch_size}
    for label, mesh_devices in (("1", devices[:1]), ("n", devices)):
        model, config = build_model("darswin-unet", "default", {"depths": (2, 2), "num_heads": (1, 1)}, seed=0)
        trainer = Trainer(model, "darswin-unet", config, max_steps=100, mesh=data_mesh(mesh_devices))
        out[f"step_ms_{label}"], out[f"compile_s_{label}"] = _time(trainer, batch, args.repeats)
    out["ratio"] = out["step_ms_n"] / out["step_ms_1"]
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}))


if __name__ == "__main__":
    main()
