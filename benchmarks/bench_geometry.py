"""Geometry speed on this CPU: prints one JSON object of medians (ms).

- grid_gather_b8_xla_ms: polar grid + bilinear gather (``sample_polar``, impl="xla", the default) of 8 images
  64 x 64 x 3 at 8 ξ values, jit(vmap). grid_gather_b8_native_ms is the same with impl="native" (the opt-in
  compiled CPU kernel of ``darswin_jax.native``, built here if needed; target <= 2 ms), timed alternately with it,
  and native_over_xla their ratio; `native` says whether the kernel could be used and for which ISA (without it
  the native figures are left out). Also the XLA path's parts: grid_b8_ms (the 8 grids alone) and gather_b8_ms
  (the gather on precomputed pixel coordinates).
- knn_table_ms: one exact k-NN table (4096 x 4) inside jit, ξ traced; target <= 5 ms.
- knn_table_b8_ms: 8 tables, jit(vmap) over ξ; target <= 20 ms.
- unproject_b8_fwd_ms / unproject_b8_fwd_bwd_ms: k-NN mean (8, 102400, C) → (8, 4096, C), C = --channels.
- scipy_ckdtree_ms (when scipy is installed): cKDTree build + query of one table on the same grid, in float64,
  the fastest host baseline, with its ratio to knn_table_ms.
Each figure is the median over --repeats timed calls after two warm-up calls, each call ended by
block_until_ready. The machine is shared and noisy (±30 %): compare medians of several runs.

Usage: python benchmarks/bench_geometry.py [--repeats 50] [--channels 96]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from darswin_jax import gather, knn, native, sampling  # noqa: E402

_MIN_MS: dict[str, float] = {}  # fastest single call per figure: the floor when the shared CPU was free


def _median_ms(fn, *args, repeats: int, key: str) -> float:
    for _ in range(2):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    _MIN_MS[key] = round(min(1e3 * min(times), _MIN_MS.get(key, float("inf"))), 3)
    return 1e3 * statistics.median(times)


def _median_host_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per figure (>= 20)")
    parser.add_argument("--channels", type=int, default=96, help="feature channels of the unprojection")
    args = parser.parse_args()
    repeats = max(args.repeats, 20)

    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(8, 64, 64, 3)).astype(np.float32))
    xis = jnp.linspace(0.0, 1.0, 8, dtype=jnp.float32)
    out: dict[str, object] = {}

    status = native.status()  # the kernel is opt-in: asked for here, so built (once) if needed
    out["native"] = status.isa if status.ok else f"off: {status.reason}"
    impls = {"grid_gather_b8_xla_ms": "xla"}
    if status.ok:
        impls["grid_gather_b8_native_ms"] = "native"
    fns = {key: jax.jit(jax.vmap(functools.partial(sampling.sample_polar, impl=impl))) for key, impl in impls.items()}
    # Alternating rounds of both, so that a change in the shared machine's load falls on both alike.
    rounds = {key: [] for key in fns}
    for _ in range(5):
        for key, fn in fns.items():
            rounds[key].append(_median_ms(fn, images, xis, repeats=max(repeats // 5, 10), key=key))
    for key, values in rounds.items():
        out[key] = statistics.median(values)
    if status.ok:
        out["native_over_xla"] = out["grid_gather_b8_native_ms"] / out["grid_gather_b8_xla_ms"]
    grids = jax.jit(jax.vmap(sampling.polar_grid))
    out["grid_b8_ms"] = _median_ms(grids, xis, repeats=repeats, key="grid_b8_ms")
    coords = jax.block_until_ready(sampling.grid_to_pixels(grids(xis)))
    out["gather_b8_ms"] = _median_ms(
        jax.jit(jax.vmap(gather.bilinear)), images, coords, repeats=repeats, key="gather_b8_ms"
    )

    one_table = jax.jit(knn.knn_table)
    out["knn_table_ms"] = _median_ms(one_table, jnp.float32(0.5), repeats=repeats, key="knn_table_ms")
    out["knn_table_b8_ms"] = _median_ms(jax.jit(jax.vmap(knn.knn_table)), xis, repeats=repeats, key="knn_table_b8_ms")

    tables = jax.block_until_ready(jax.vmap(knn.knn_table)(xis))
    feats = jnp.asarray(rng.normal(size=(8, 102400, args.channels)).astype(np.float32))
    unproject = jax.jit(jax.vmap(knn.unproject))
    out["unproject_b8_fwd_ms"] = _median_ms(unproject, feats, tables, repeats=repeats, key="unproject_b8_fwd_ms")
    fwd_bwd = jax.jit(jax.value_and_grad(lambda f, t: jnp.sum(jax.vmap(knn.unproject)(f, t) ** 2)))
    out["unproject_b8_fwd_bwd_ms"] = _median_ms(
        fwd_bwd, feats, tables, repeats=max(repeats // 2, 20), key="unproject_b8_fwd_bwd_ms"
    )
    out["unproject_channels"] = args.channels
    del feats

    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        grid = np.asarray(sampling.polar_grid(0.5), np.float64).reshape(-1, 2)
        pixels = knn.pixel_offsets(64).astype(np.float64)

        def ckdtree():
            cKDTree(grid, balanced_tree=False, compact_nodes=False).query(pixels, 4)

        out["scipy_ckdtree_ms"] = _median_host_ms(ckdtree, repeats)
        out["ckdtree_over_knn_table"] = out["scipy_ckdtree_ms"] / out["knn_table_ms"]

    out["min_ms"] = dict(_MIN_MS)
    out["targets_ms"] = {"grid_gather_b8_native_ms": 2.0, "knn_table_ms": 5.0, "knn_table_b8_ms": 20.0}
    out["jax"] = jax.__version__
    out["devices"] = [str(d) for d in jax.devices()]
    out["cpu_count"] = os.cpu_count()
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    out["load_avg_1min"] = os.getloadavg()[0]  # > cpu_count: other processes shared the CPU during the run
    out["repeats"] = repeats
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}))


if __name__ == "__main__":
    main()
