"""Built-in scene generation speed: prints one JSON object.

- per style (random, heldout, classic): CPU seconds per 512 x 1024 panorama, median and maximum of --repeats scenes
  rendered afresh in this process (CPU time, so that other work on the machine counts less);
- with --default-run: the wall time to render what `python train.py --xi-band medium` renders from an empty cache
  (the 300 depth panoramas at 512 x 1024 and the pre-training's 600 at 256 x 512, default style), with the worker
  processes `ProceduralSource` uses, into a throw-away cache.

Usage: python benchmarks/bench_scenes.py [--repeats 12] [--default-run]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from darswin_jax.data.procedural import (  # noqa: E402
    DEFAULT_STYLE,
    PANORAMAS,
    SCENE_STYLES,
    ProceduralSource,
    render_panorama,
    scene_of,
)
from darswin_jax.train.recipes import PRETRAIN  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=12)
    parser.add_argument("--default-run", action="store_true")
    args = parser.parse_args()
    out: dict = {"cpu_count": os.cpu_count()}
    for style in SCENE_STYLES:
        cpu = []
        for i in range(args.repeats):
            scene = scene_of(style, (54321, i))
            t = time.process_time()
            render_panorama(scene, 512)
            cpu.append(time.process_time() - t)
        out[f"{style}_512x1024_cpu_s_median"] = round(statistics.median(cpu), 3)
        out[f"{style}_512x1024_cpu_s_max"] = round(max(cpu), 3)
    if args.default_run:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            ProceduralSource(PANORAMAS, height=512, style=DEFAULT_STYLE, cache=tmp, progress=False)
            ProceduralSource(PRETRAIN.panoramas, height=256, seed=1, style=DEFAULT_STYLE, cache=tmp, progress=False)
            out["default_run_generation_wall_s"] = round(time.perf_counter() - t, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
