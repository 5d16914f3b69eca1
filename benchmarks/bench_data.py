"""Data pipeline speed: prints one JSON object of medians.

- loader: batches/s of training batches (batch 8, ξ drawn per sample, random yaw, augmentation, render 512 →
  64) with the prefetch thread, measured at the consumer; with --paper-step-s (the paper-size model's batch-8
  training step measured on this host, e.g. `benchmarks/bench_model.py`'s train_step_b8_ms / 1000) also the bar,
  10x that step's rate, and whether the loader meets it (no bar without it: a step timed on another day or
  machine would mislead);
- fisheye: seconds per fisheye sample (512² render, one thread);
- generation: seconds per 512 x 1024 panorama of the default scene style (rendered afresh; per style and with
  the worker processes: bench_scenes.py);
- test sets: seconds to build the 21 fixed-ξ test sets of the default source (into a throw-away cache).
The machine is shared and noisy: the figures are medians of repeated runs.

Usage: python benchmarks/bench_data.py [--count 300] [--batches 40] [--paper-step-s S]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from darswin_jax.data import Loader, open_source, render_panorama, render_sample, test_sets  # noqa: E402
from darswin_jax.data.procedural import DEFAULT_STYLE, scene_of  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=300, help="procedural panoramas of the source (default 300)")
    parser.add_argument("--batches", type=int, default=40, help="loader batches timed per run")
    parser.add_argument("--runs", type=int, default=3, help="loader runs (the median is reported)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--paper-step-s",
        type=float,
        default=None,
        help="the paper-size model's batch-8 train step measured on this host (s): prints the 10x bar",
    )
    args = parser.parse_args()
    if args.paper_step_s is not None and not args.paper_step_s > 0:
        parser.error(f"--paper-step-s must be positive, got {args.paper_step_s}")

    source = open_source(None, count=args.count)
    # Loader throughput, measured where the trainer sees it (after the warm-up batch).
    rates = []
    for run in range(args.runs):
        loader = Loader(source, batch_size=8, xi_range=(0.0, 1.0), seed=run, workers=args.workers)
        next(loader)
        start = time.perf_counter()
        for _ in range(args.batches):
            next(loader)
        rates.append(args.batches / (time.perf_counter() - start))
        loader.close()
    # One fisheye sample, single thread.
    rng = np.random.default_rng(0)
    sample_s = []
    for i in range(30):
        t = time.perf_counter()
        render_sample(
            source,
            i % len(source),
            float(rng.uniform(0, 1)),
            yaw_deg=float(rng.uniform(0, 360)),
            rng=rng,
            augment="published",
        )
        sample_s.append(time.perf_counter() - t)
    # Panorama generation, afresh.
    gen_s = []
    for i in range(5):
        t = time.perf_counter()
        render_panorama(scene_of(DEFAULT_STYLE, (12345, i)), 512)
        gen_s.append(time.perf_counter() - t)
    # The 21 test sets, from scratch.
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        sets = test_sets(source, cache=tmp, progress=False)
        testset_s = time.perf_counter() - t
    loader_rate = statistics.median(rates)
    target = {}
    if args.paper_step_s is not None:
        bar = 10.0 / args.paper_step_s
        target = {
            "target_batches_per_s": round(bar, 2),
            "target_basis": f"10x the paper-size model's batch-8 step of {args.paper_step_s} s (--paper-step-s)",
            "meets_target": bool(loader_rate >= bar),
        }
    print(
        json.dumps(
            {
                "loader_batches_per_s_median": round(loader_rate, 2),
                "loader_batches_per_s_runs": [round(r, 2) for r in rates],
                "loader_batch_size": 8,
                "loader_workers": args.workers,
                **target,
                "fisheye_sample_s_median": round(statistics.median(sample_s), 4),
                "panorama_512x1024_generation_s_median": round(statistics.median(gen_s), 3),
                "testsets_21_build_s": round(testset_s, 2),
                "testset_images_per_set": int(len(next(iter(sets.values()))["xi"])),
                "source_panoramas": len(source),
            }
        )
    )


if __name__ == "__main__":
    main()
