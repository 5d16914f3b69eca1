"""DarSwin-Unet speed and memory on this machine: prints one JSON object of medians.

    python benchmarks/bench_model.py                      # the paper config (84.4 M parameters)
    python benchmarks/bench_model.py --config small --repeats 3
    python benchmarks/bench_model.py --reference ref.json  # + vs_reference: each key's ratio to ref.json's

Keys: forward_b1_ms, forward_b8_ms (eval mode, jitted, k-NN tables given), train_step_b8_ms (forward + SILog loss +
backward + SGD momentum/weight-decay update, train mode: drop path and BatchNorm batch statistics), peak_rss_mb
(process peak; the training section starts as the training loop does: the forward programs dropped, freed heap
returned to the OS after initialisation and compilation, the optimiser state created after compiling),
peak_rss_forward_mb / peak_rss_compile_mb: the peak so far after the forward timings / after compiling the
train step; compile_s (train step), compile_forward_s (B=8 forward); *_cpu_ms: the process CPU time of the
same calls (all threads), a figure less disturbed by other jobs on a shared machine.
--reference FILE: a JSON object with any of these keys (another implementation's or another commit's figures,
measured by the user, best on the same host just before or after): vs_reference holds this run's value over the
file's for every numeric key both have. Without it no ratio is printed: figures of another day or machine mislead.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import sys
import time

# Kept only so that the paper-config figures of docs/model.md stay comparable: they were measured with the flag,
# and the paper config has not been timed without it (docs/performance.md#slow-reduce-fusion).
_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

from darswin_jax import models  # noqa: E402
from darswin_jax._memory import release_unused_memory  # noqa: E402
from darswin_jax.train.losses import silog_loss  # noqa: E402
from darswin_jax.train.optim import make_optimizer  # noqa: E402


def _reference(path: str) -> dict[str, float]:
    """The numeric entries of a reference JSON object (ValueError naming the file when it is not one)."""
    try:
        ref = json.loads(pathlib.Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"--reference {path}: not a readable JSON file ({err})") from None
    if not isinstance(ref, dict):
        raise ValueError(f"--reference {path}: expected a JSON object of figures, got {type(ref).__name__}")
    out = {k: float(v) for k, v in ref.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    if not out:
        raise ValueError(f"--reference {path}: no numeric figures in it")
    return out


def _inputs(batch: int, config, seed: int):
    from darswin_jax import knn

    rng = np.random.default_rng(seed)
    s = config.image_size
    image = jnp.asarray(rng.normal(size=(batch, s, s, 3)).astype(np.float32))
    xi = jnp.asarray(rng.uniform(0, 1, size=batch).astype(np.float32))
    table = jax.jit(jax.vmap(lambda x: knn.knn_table(x, k=4, image_size=s, **config.grid_options())))(xi)
    depth = jnp.asarray(rng.uniform(0.5, 8.0, size=(batch, s, s)).astype(np.float32))
    return image, xi, jax.block_until_ready(table), depth, depth > 0


def _peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def _time(fn, repeats: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds of fn() (CPU time is less sensitive to other load)."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="paper")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--override", action="append", default=[], help="FIELD=VALUE (JSON value), repeatable")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--reference", metavar="FILE", help="JSON of figures (this script's keys) to print ratios to")
    args = parser.parse_args(argv)
    try:
        reference = _reference(args.reference) if args.reference else None
    except ValueError as err:
        parser.error(str(err))
    overrides = {}
    for item in args.override:
        key, value = item.split("=", 1)
        overrides[key] = json.loads(value)
    config = models.get_config(args.config, **overrides)
    model = models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1))
    # The eager initialisation's temporaries and cached small programs, as the Trainer does for a model this size.
    release_unused_memory(clear_jax_caches=True)
    out: dict = {"config": args.config, "overrides": overrides, "params": models.count_params(model)}

    model.eval()
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    @jax.jit
    def forward(params, rest, image, xi, table):
        return nnx.merge(graphdef, params, rest, copy=True)(image, xi, table)

    for batch in (1, 8):
        image, xi, table, _, _ = _inputs(batch, config, batch)
        t = time.perf_counter()
        compiled = forward.lower(params, rest, image, xi, table).compile()
        if batch == 8:
            out["compile_forward_s"] = round(time.perf_counter() - t, 2)
        jax.block_until_ready(compiled(params, rest, image, xi, table))
        wall, cpu = _time(lambda c=compiled, i=image, x=xi, tb=table: c(params, rest, i, x, tb), args.repeats)
        out[f"forward_b{batch}_ms"], out[f"forward_b{batch}_cpu_ms"] = round(wall, 1), round(cpu, 1)
        print(f"forward B={batch}: {out[f'forward_b{batch}_ms']} ms", file=sys.stderr)

    out["peak_rss_forward_mb"] = _peak_rss_mb()
    # The training section starts as a training process does: no forward programs compiled, freed heap returned.
    del compiled, forward
    release_unused_memory(clear_jax_caches=True)
    if not args.skip_train:
        model.train()
        graphdef_t, params, rest = nnx.split(model, nnx.Param, ...)
        tx = make_optimizer(100_000)  # the published SGD: momentum 0.9, weight decay 1e-4, poly lr from 0.01
        opt_shapes = jax.eval_shape(tx.init, params)  # the state itself is created after compiling, as the Trainer does

        def train_step(params, rest, opt_state, image, xi, table, depth, mask):
            def loss_fn(p, rest):
                m = nnx.merge(graphdef_t, p, rest, copy=True)
                pred = m(image, xi, table)
                return silog_loss(pred, depth, mask), nnx.state(m, nnx.Not(nnx.Param))

            (loss, new_rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, rest)
            updates, opt_state = tx.update(grads, opt_state, params)
            return optax.apply_updates(params, updates), new_rest, opt_state, loss

        step = jax.jit(train_step, donate_argnums=(0, 1, 2))
        image, xi, table, depth, mask = _inputs(8, config, 8)
        t = time.perf_counter()
        compiled = step.lower(params, rest, opt_shapes, image, xi, table, depth, mask).compile()
        out["compile_s"] = round(time.perf_counter() - t, 2)
        out["peak_rss_compile_mb"] = _peak_rss_mb()
        release_unused_memory()  # as the training loop does after compiling its step
        state = [params, rest, tx.init(params)]
        release_unused_memory()  # the initialiser's temporaries, as the Trainer does

        def run():
            state[0], state[1], state[2], loss = compiled(*state, image, xi, table, depth, mask)
            return loss

        jax.block_until_ready(run())
        wall, cpu = _time(run, args.repeats)
        out["train_step_b8_ms"], out["train_step_b8_cpu_ms"] = round(wall, 1), round(cpu, 1)
        out["loss_finite"] = bool(np.isfinite(float(run())))

    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    out["peak_rss_mb"] = _peak_rss_mb()
    if reference is not None:
        out["reference"] = args.reference
        out["vs_reference"] = {
            k: round(out[k] / v, 3)
            for k, v in reference.items()
            if isinstance(out.get(k), (int, float)) and not isinstance(out[k], bool) and v
        }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
