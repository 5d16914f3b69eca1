"""One prepared check of the package on a GPU (or any JAX device): one JSON and a short log in --out.

    python benchmarks/gpu_check.py --out OUT              # full sizes where the default device is not a CPU
    python benchmarks/gpu_check.py --out OUT --small      # smallest sizes (the default on a CPU-only host)

No install is needed (the repository is put first on sys.path, here and in the tests' subprocess). Sections, in
this order (each timed and guarded: one that fails records its error and the run goes on; once --budget-s is
spent the remaining ones are skipped with a note; OUT/gpu_check.json is rewritten at the start and end of each):
- environment: versions, devices, device memory, host CPUs, XLA/JAX variables;
- tests: a chosen subset of the test suite run on the default device in a subprocess (`TESTS`), matmul precision
  "highest"; pass/fail counts and the failures' names (raw output: OUT/tests.txt);
- parity: the model's eval forward and one training step (loss, gradient norms) on the host CPU
  (`jax.devices("cpu")`) and on the default device from the same weights and inputs, within `PARITY_TOLERANCE`;
  on a GPU also under matmul precision "highest" (the default may use TF32). On a CPU-only host it compares the CPU
  with itself;
- paper: the paper config's train step and eval forward at each batch size (B = 8 and 32), medians over repeats,
  compile times, the compiled programs' memory and the device's peak memory, with the platform's choices
  (`darswin_jax.backend.DEFAULTS`, "baseline") and with `hand_vjp` flipped;
- formulations: the gathers written for XLA:CPU against their plain alternatives (the polar bilinear gather as four
  gathers against one gather and a sum; the k-NN mean as four gathers with a scatter-add backward against one
  gather and a mean under autodiff; the native CPU kernel where the device is a CPU);
- loader: the data loader's images/s with the host's cores (and with its default 2 workers);
- default_recipe: steps of `train.recipes.DEFAULT` (its model and optimiser, from scratch: no pre-training) through
  the package's `Trainer` on loader batches of the built-in scenes, images/s and the time spent waiting for data;
- paper_variants: the other formulations of the paper config (remat, fused_expansion, fused_tile), last because
  each costs a compile.
`summary` holds the ratios to choose per-backend defaults from (docs/performance.md#gpu-check).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import importlib.metadata
import json
import os
import pathlib
import platform
import re
import statistics
import subprocess
import sys
import time
import traceback
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

from darswin_jax import backend, knn, models, native, sampling  # noqa: E402
from darswin_jax.models.io import build_model, knn_tables  # noqa: E402
from darswin_jax.train.losses import silog_loss  # noqa: E402
from darswin_jax.train.optim import make_optimizer  # noqa: E402
from darswin_jax.train.recipes import DEFAULT, PAPER  # noqa: E402

SCHEMA = 1
SECTIONS = ("environment", "tests", "parity", "paper", "formulations", "loader", "default_recipe", "paper_variants")
# float32 on both sides. Depth is 8·sigmoid (metres); the loss and the gradient norms are compared relatively.
PARITY_TOLERANCE = {"depth_max_abs_m": 1e-3, "loss_rel": 1e-4, "grad_norm_rel": 1e-3}
TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}

# The tests that matter on another backend: the geometry against the authors' golden values and brute force, the
# loss, the converted golden model's every intermediate, the model's exactness claims and every hand-written
# backward rule against autodiff. Deselected: the CPU kernel, host-only searches, CLI and file-format tests.
TESTS = {
    "files": [
        "tests/test_gather.py", "tests/test_sampling.py", "tests/test_knn.py", "tests/test_train_losses.py",
        "tests/test_models_convert.py", "tests/test_models_darswin_unet.py", "tests/test_models_swin.py",
        "tests/test_models_layers.py", "tests/test_autodiff.py", "tests/test_backend.py",
    ],
    # The models' modules only for their exactness checks (golden values, fused and hand-written gradients).
    "k": "not native and not search and not sparsity and not scipy and not ray and not pth "
         "and not cli and not unknown and not loadable and (not (test_models_darswin_unet.py or test_models_swin.py "
         "or test_models_layers.py) or golden or fused_expansion or shifted_block or stage_scan or vjps or "
         "equal_autodiff or conv3x3 or batchnorm_follows or recomputed)",
}  # fmt: skip
SMALL_TESTS = {"files": ["tests/test_gather.py"], "k": "conventions or errors"}


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What the sections run: the full check (a GPU) or its smallest form (a CPU, the test)."""

    name: str
    config: str  # the model config of parity / paper / paper_variants
    overrides: dict
    batches: tuple[int, ...]
    repeats: int
    tests: dict
    tests_timeout_s: float
    gather_batches: tuple[int, ...]
    gather_channels: int
    loader_batches: int
    panoramas: int
    panorama_height: int
    render_size: int
    recipe_steps: int
    recipe_batch: int
    recipe_overrides: dict
    variants: tuple[str, ...] | None  # paper_variants to run (None: all)


FULL = Sizes(
    name="full", config="paper", overrides={}, batches=(8, 32), repeats=10, tests=TESTS, tests_timeout_s=150.0,
    gather_batches=(8, 32), gather_channels=96, loader_batches=24, panoramas=40, panorama_height=512,
    render_size=512, recipe_steps=300, recipe_batch=DEFAULT.batch_size, recipe_overrides={}, variants=None,
)  # fmt: skip
# The CPU-sized check: a two-stage default model stands in for the paper's, the same code paths at the least cost.
SMALL = Sizes(
    name="small", config=DEFAULT.config, overrides=TWO_STAGES, batches=(2,), repeats=2, tests=SMALL_TESTS,
    tests_timeout_s=120.0, gather_batches=(2,), gather_channels=8, loader_batches=2, panoramas=4,
    panorama_height=64, render_size=64, recipe_steps=3, recipe_batch=2, recipe_overrides=TWO_STAGES, variants=(),
)  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# The run: sections, budget, output.


class Check:
    def __init__(self, out: pathlib.Path, budget_s: float, sizes: Sizes, argv: list[str]):
        self.out = out
        self.budget_s = budget_s
        self.sizes = sizes
        self.start = time.perf_counter()
        self.result: dict[str, Any] = {
            "schema": SCHEMA,
            "command": [sys.executable, pathlib.Path(__file__).name, *argv],
            "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "size": sizes.name,
            "budget_s": budget_s,
            "sections": {},
            "summary": {},
        }
        self.log_path = out / "gpu_check.log"
        self.log_path.write_text("")
        self.cache: dict[str, Any] = {}  # what later sections reuse (weights, programs)
        self.current: dict[str, Any] = {}

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def remaining(self) -> float:
        return self.budget_s - self.elapsed()

    def log(self, message: str) -> None:
        line = f"[{self.elapsed():6.1f} s] {message}"
        print(line, file=sys.stderr, flush=True)
        with open(self.log_path, "a") as f:
            f.write(line + "\n")

    def write(self) -> None:
        self.result["elapsed_s"] = round(self.elapsed(), 1)
        path = self.out / "gpu_check.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.result, indent=1, default=_json_default) + "\n")
        os.replace(tmp, path)  # a killed run leaves the last complete JSON

    def run(self, name: str, fn) -> None:
        if self.remaining() <= 0:
            note = f"skipped: the budget of {self.budget_s:g} s was spent after {self.elapsed():.0f} s"
            self.result["sections"][name] = {"status": "skipped", "note": note}
            self.log(f"{name}: {note}")
            self.write()
            return
        record: dict[str, Any] = {"status": "running"}
        self.result["sections"][name] = record
        self.current = record  # a section may fill it as it goes: a killed run keeps what it wrote
        self.write()
        self.log(f"{name}: start")
        t = time.perf_counter()
        try:
            record.update(fn(self) or {})
            record["status"] = "ok"
        except Exception as error:  # noqa: BLE001 - a section's failure is a result; the next section runs
            record["status"] = "error"
            record["error"] = f"{type(error).__name__}: {error}"[:2000]
            record["traceback"] = traceback.format_exc()[-6000:]
        record["seconds"] = round(time.perf_counter() - t, 1)
        self.log(f"{name}: {record['status']} in {record['seconds']} s" + _headline(name, record))
        self.result["summary"] = _summary(self.result["sections"])
        self.write()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    return str(value)


def _headline(name: str, record: dict) -> str:
    if record["status"] == "error":
        return f": {record['error'][:300]}"
    keys = {
        "tests": ("passed", "failed", "errors", "skipped"),
        "parity": ("passed",),
        "loader": ("images_per_s",),
        "default_recipe": ("steps", "images_per_s", "data_wait_fraction"),
    }.get(name, ())
    parts = [f"{k} {record[k]}" for k in keys if k in record]
    return (": " + ", ".join(parts)) if parts else ""


def _summary(sections: dict) -> dict:
    """The figures to choose a platform's defaults from: each formulation's step time over the baseline's, and
    whether the loader keeps up with the training steps."""
    out: dict[str, Any] = {}
    rows = {}
    for name in ("paper", "paper_variants"):
        rows.update(sections.get(name, {}).get("results", {}))
    base = rows.get("baseline", {})
    ratios = {}
    for variant, per_batch in rows.items():
        if variant == "baseline":
            continue
        for batch, row in per_batch.items():
            ref = base.get(batch, {})
            for key in ("train_step_ms", "forward_ms", "train_temp_mb"):
                if isinstance(row.get(key), (int, float)) and isinstance(ref.get(key), (int, float)) and ref[key]:
                    ratios.setdefault(variant, {}).setdefault(batch, {})[key] = round(row[key] / ref[key], 3)
    if ratios:
        out["over_baseline"] = ratios
    loader = sections.get("loader", {}).get("images_per_s")
    if isinstance(loader, (int, float)):
        fed = {}
        for batch, row in base.items():
            if isinstance(row.get("train_images_per_s"), (int, float)):
                fed[f"paper_train_b{batch}"] = round(loader / row["train_images_per_s"], 2)
        recipe = sections.get("default_recipe", {}).get("step_images_per_s")
        if isinstance(recipe, (int, float)):
            fed["default_recipe_step"] = round(loader / recipe, 2)
        out["loader_over_step_images_per_s"] = fed  # > 1: one loader process keeps that step fed
    return out


# ---------------------------------------------------------------------------------------------------------------
# Helpers.


def _time_ms(fn, repeats: int) -> dict:
    """Median and minimum wall ms of fn() (each call ended by block_until_ready), after the call that warms up."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append((time.perf_counter() - t) * 1e3)
    return {"median_ms": round(statistics.median(times), 2), "min_ms": round(min(times), 2), "repeats": repeats}


def _mb(value: float | int | None) -> float | None:
    return None if value is None else round(value / 2**20, 1)


def _memory_stats(device) -> dict | None:
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - some backends do not implement it
        return None
    return dict(stats) if stats else None


def _peak_mb(device) -> float | None:
    stats = _memory_stats(device)
    return None if stats is None else _mb(stats.get("peak_bytes_in_use"))


def _program_memory(compiled) -> dict | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return None
    if m is None:
        return None
    out = {k: _mb(getattr(m, f"{k}_size_in_bytes", None)) for k in ("argument", "output", "alias", "temp")}
    out["peak_mb"] = _mb(getattr(m, "peak_memory_in_bytes", None))
    return {f"{k}_mb" if k != "peak_mb" else k: v for k, v in out.items()}


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-30)


def _device() -> jax.Device:
    return jax.devices()[0]


def _is_cpu(device) -> bool:
    return backend.normalise(device.platform) == "cpu"


# ---------------------------------------------------------------------------------------------------------------
# The model under test: one set of weights (made on the host CPU), per-variant programs.


class ModelBench:
    """The config of parity / paper: its weights once, and per variant (speed-field overrides) its compiled eval
    forward and SGD train step (the published recipe's optimiser) for a device and batch size."""

    def __init__(self, sizes: Sizes):
        self.name, self.overrides = sizes.config, dict(sizes.overrides)
        cpu = jax.devices("cpu")[0]
        # The device's choices, made explicit so that every program (on the CPU too) runs the same formulations.
        with backend.use(_device().platform):
            config = models.get_config(self.name, **self.overrides)
            self.base = {name: config.speed_option(name) for name in backend.MODEL_FIELDS}
        t = time.perf_counter()
        with jax.default_device(cpu):
            model = models.DarSwinUnet(self.config({}), rngs=nnx.Rngs(params=0, dropout=1))
            _, self.params, self.rest = nnx.split(model, nnx.Param, ...)
        self.init_s = round(time.perf_counter() - t, 1)
        self.num_params = models.count_params(model)
        self.tx = make_optimizer(10_000, base_lr=PAPER.lr, optimizer=PAPER.optimizer, warmup_steps=PAPER.warmup_steps)
        self.programs: dict[tuple, Any] = {}

    def config(self, variant: dict) -> models.ModelConfig:
        return models.get_config(self.name, **self.overrides, **{**self.base, **variant})

    def inputs(self, batch: int, device) -> dict:
        rng = np.random.default_rng(batch)
        s = 64
        depth = rng.uniform(0.5, 8.0, size=(batch, s, s)).astype(np.float32)
        host = {
            "image": rng.normal(size=(batch, s, s, 3)).astype(np.float32),
            "xi": rng.uniform(0.0, 1.0, size=batch).astype(np.float32),
            "depth": depth,
            "mask": rng.uniform(size=depth.shape) < 0.9,
        }
        return jax.device_put(host, device)

    def state(self, device) -> tuple[Any, Any]:
        # Fresh copies (also on the weights' own device): the train step donates them.
        return jax.device_put((self.params, self.rest), device, may_alias=False)

    def _graphdef(self, config, train: bool):
        abstract = nnx.eval_shape(lambda: models.DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1)))
        abstract.train() if train else abstract.eval()
        return nnx.split(abstract, nnx.Param, ...)[0]

    def forward(self, variant: dict, batch: int, device, precision: str | None = None):
        """(compiled eval forward (params, rest, image, xi) → depth, compile seconds), cached."""
        key = ("forward", tuple(sorted(variant.items())), batch, device.id, device.platform, precision)
        if key not in self.programs:
            config = self.config(variant)
            graphdef = self._graphdef(config, train=False)

            def fwd(params, rest, image, xi):
                model = nnx.merge(graphdef, params, rest, copy=True)
                return model(image, xi, knn_tables("darswin-unet", config, xi))

            params, rest = self.state(device)
            x = self.inputs(batch, device)
            t = time.perf_counter()
            with _precision(precision):
                compiled = jax.jit(fwd).lower(params, rest, x["image"], x["xi"]).compile()
            self.programs[key] = (compiled, round(time.perf_counter() - t, 2))
        return self.programs[key]

    def train_step(self, variant: dict, batch: int, device, precision: str | None = None):
        """(compiled step (params, rest, opt_state, batch) → (params, rest, opt_state, loss, grad norms), compile s),
        cached. Train mode: drop path and BatchNorm batch statistics; k-NN / cell tables inside, as the Trainer."""
        key = ("train", tuple(sorted(variant.items())), batch, device.id, device.platform, precision)
        if key not in self.programs:
            config = self.config(variant)
            graphdef, tx = self._graphdef(config, train=True), self.tx

            def step(params, rest, opt_state, x):
                def loss_fn(p):
                    model = nnx.merge(graphdef, p, rest, copy=True)
                    pred = model(x["image"], x["xi"], knn_tables("darswin-unet", config, x["xi"]))
                    return silog_loss(pred, x["depth"], x["mask"]), nnx.state(model, nnx.Not(nnx.Param))

                (loss, new_rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
                updates, opt_state = tx.update(grads, opt_state, params)
                norms = {str(k): optax.global_norm(v) for k, v in grads.items()}
                norms["total"] = optax.global_norm(grads)
                return optax.apply_updates(params, updates), new_rest, opt_state, loss, norms

            params, rest = self.state(device)
            opt_shapes = jax.eval_shape(tx.init, params)
            opt_shapes = jax.tree.map(
                lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=jax.sharding.SingleDeviceSharding(device)),
                opt_shapes,
            )
            t = time.perf_counter()
            with _precision(precision):
                lowered = jax.jit(step, donate_argnums=(0, 1, 2)).lower(
                    params, rest, opt_shapes, self.inputs(batch, device)
                )
                compiled = lowered.compile()
            self.programs[key] = (compiled, round(time.perf_counter() - t, 2))
        return self.programs[key]

    def drop(self, variant: dict) -> None:
        """Forget a variant's compiled programs (their device memory)."""
        key = tuple(sorted(variant.items()))
        for k in [k for k in self.programs if k[1] == key]:
            del self.programs[k]


def _precision(precision: str | None):
    return jax.default_matmul_precision(precision) if precision else contextlib.nullcontext()


def _bench(check: Check) -> ModelBench:
    if "bench" not in check.cache:
        check.cache["bench"] = ModelBench(check.sizes)
    return check.cache["bench"]


# ---------------------------------------------------------------------------------------------------------------
# Sections.


def section_environment(check: Check) -> dict:
    import flax
    import jaxlib

    def version(distribution: str) -> str | None:
        try:
            return importlib.metadata.version(distribution)
        except importlib.metadata.PackageNotFoundError:
            return None

    devices = []
    for d in jax.devices():
        stats = _memory_stats(d)
        devices.append(
            {
                "id": d.id,
                "platform": d.platform,
                "device_kind": d.device_kind,
                "process_index": d.process_index,
                "memory_limit_mb": None if stats is None else _mb(stats.get("bytes_limit")),
                "memory_in_use_mb": None if stats is None else _mb(stats.get("bytes_in_use")),
            }
        )
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or None
        )
    except Exception:  # noqa: BLE001 - no git or no repository: the tree was copied
        commit = None
    names = ("TF_CPP_MIN_LOG_LEVEL", "TF_GPU_ALLOCATOR", "CUDA_VISIBLE_DEVICES", "OMP_NUM_THREADS")
    env = {k: v for k, v in os.environ.items() if k.startswith(("XLA_", "JAX_", "DARSWIN_")) or k in names}
    return {
        "python": sys.version.split()[0],
        "versions": {
            "jax": jax.__version__,
            "jaxlib": jaxlib.__version__,
            "flax": flax.__version__,
            "optax": optax.__version__,
            "numpy": np.__version__,
            "orbax-checkpoint": version("orbax-checkpoint"),
            "opencv": version("opencv-python-headless") or version("opencv-python"),
            "torch": version("torch"),
            "pytest": version("pytest"),
        },
        "default_backend": jax.default_backend(),
        "devices": devices,
        "device_count": jax.device_count(),
        "process_count": jax.process_count(),
        "host": {"cpus": os.cpu_count(), "machine": platform.machine(), "load_average_1min": os.getloadavg()[0]},
        "environment": env,
        "matmul_precision": jax.config.jax_default_matmul_precision,
        "backend_defaults": backend.DEFAULTS.get(backend.normalise(jax.default_backend()), backend.DEFAULTS["gpu"]),
        "commit": commit,
        "sizes": dataclasses.asdict(check.sizes),
    }


# pytest -v's per-test lines ("tests/t.py::name[id] PASSED  [ 10%]"; ids may hold spaces) and -r's summary lines.
_RESULT = re.compile(r"^(tests/\S+?::.+?) (PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS)(?:\s|$)")
_SUMMARY_LINE = re.compile(r"^(FAILED|ERROR) (tests/.+?)(?: - (.*))?$")


def section_tests(check: Check) -> dict:
    """The chosen tests in a subprocess on the default device; counts from its per-test lines, so that a run cut
    short by the timeout still reports what finished."""
    spec = check.sizes.tests
    timeout = max(10.0, min(check.sizes.tests_timeout_s, check.remaining() - 5))
    command = [sys.executable, "-m", "pytest", "-v", "-rfE", "-p", "no:cacheprovider", *spec["files"], "-k", spec["k"]]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    # Beside this process, which holds most of the device's memory, the tests allocate what they use.
    env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    # Correctness against float32 golden values: no TF32 (the parity section measures the default precision).
    env["JAX_DEFAULT_MATMUL_PRECISION"] = "highest"
    env.setdefault("MPLBACKEND", "Agg")
    t = time.perf_counter()
    try:
        proc = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        output, code, timed_out = proc.stdout + proc.stderr, proc.returncode, False
    except subprocess.TimeoutExpired as expired:
        output = (
            (expired.stdout or b"").decode(errors="replace")
            if isinstance(expired.stdout, bytes)
            else (expired.stdout or "")
        )
        code, timed_out = None, True
    (check.out / "tests.txt").write_text(output[-400_000:])
    outcomes: dict[str, str] = {}
    reasons: dict[str, str] = {}
    for line in output.splitlines():
        m = _RESULT.match(line)
        if m:
            outcomes[m.group(1)] = m.group(2)
        m = _SUMMARY_LINE.match(line)
        if m and m.group(3):
            reasons[m.group(2)] = m.group(3)[:300]
    counts = {
        key: sum(v == word for v in outcomes.values())
        for key, word in (("passed", "PASSED"), ("failed", "FAILED"), ("errors", "ERROR"), ("skipped", "SKIPPED"))
    }
    bad = [name for name, v in outcomes.items() if v in ("FAILED", "ERROR")]
    return {
        "command": command[1:],
        "matmul_precision": "highest",
        "exit_code": code,
        "timed_out": timed_out,
        "timeout_s": round(timeout, 1),
        "wall_s": round(time.perf_counter() - t, 1),
        **counts,
        "failures": [{"test": name, "reason": reasons.get(name)} for name in bad],
        "tail": output[-1500:] if (code not in (0, None) and not outcomes) else None,
    }


def _one_run(bench: ModelBench, device, batch: int, precision: str | None) -> dict:
    """The eval forward's depth and one train step's loss and gradient norms on `device`."""
    with jax.default_device(device):
        x = bench.inputs(batch, device)
        params, rest = bench.state(device)
        fwd, _ = bench.forward({}, batch, device, precision)
        depth = np.asarray(fwd(params, rest, x["image"], x["xi"]))
        step, _ = bench.train_step({}, batch, device, precision)
        opt_state = jax.device_put(bench.tx.init(params), device)
        _, _, _, loss, norms = step(params, rest, opt_state, x)
        return {"depth": depth, "loss": float(loss), "norms": {k: float(v) for k, v in norms.items()}}


def _compare(ref: dict, got: dict) -> dict:
    tol = PARITY_TOLERANCE
    depth_diff = np.abs(got["depth"].astype(np.float64) - ref["depth"])
    norm_rel = {k: _rel(got["norms"][k], ref["norms"][k]) for k in ref["norms"]}
    worst = max(norm_rel.values())
    out = {
        "depth_max_abs_m": float(depth_diff.max()),
        "depth_mean_abs_m": float(depth_diff.mean()),
        "loss": got["loss"],
        "loss_rel": _rel(got["loss"], ref["loss"]),
        "grad_norm_rel_max": worst,
        "grad_norm_rel": {k: float(f"{v:.3g}") for k, v in norm_rel.items()},
        "finite": bool(np.isfinite(got["depth"]).all() and np.isfinite(got["loss"])),
    }
    out["passed"] = bool(
        out["finite"]
        and out["depth_max_abs_m"] <= tol["depth_max_abs_m"]
        and out["loss_rel"] <= tol["loss_rel"]
        and worst <= tol["grad_norm_rel"]
    )
    return out


def section_parity(check: Check) -> dict:
    bench = _bench(check)
    batch = check.sizes.batches[0]
    cpu, device = jax.devices("cpu")[0], _device()
    ref = _one_run(bench, cpu, batch, None)
    results = {"default_precision": _compare(ref, _one_run(bench, device, batch, None))}
    if not _is_cpu(device):  # XLA:CPU computes float32 matmuls in full precision whatever the setting
        results["highest_precision"] = _compare(ref, _one_run(bench, device, batch, "highest"))
        for key in list(bench.programs):
            if key[-1] == "highest" or key[4] == cpu.platform:
                del bench.programs[key]
    return {
        "config": bench.name,
        "overrides": bench.overrides,
        "formulations": bench.base,
        "params": bench.num_params,
        "init_s": bench.init_s,
        "batch": batch,
        "reference": f"{cpu} ({cpu.device_kind})",
        "device": f"{device} ({device.device_kind})",
        "reference_loss": ref["loss"],
        "reference_grad_norms": ref["norms"],
        "tolerance": PARITY_TOLERANCE,
        "results": results,
        # The verdict: the device at full float32 precision (on a CPU-only host the CPU against itself).
        "passed": results.get("highest_precision", results["default_precision"])["passed"],
    }


def _bench_row(check: Check, bench: ModelBench, variant: dict, batch: int, *, forward: bool) -> dict:
    device = _device()
    repeats = check.sizes.repeats
    row: dict[str, Any] = {}
    x = bench.inputs(batch, device)
    if forward:
        compiled, compile_s = bench.forward(variant, batch, device)
        args = (*bench.state(device), x["image"], x["xi"])
        row["forward_compile_s"] = compile_s
        timing = _time_ms(lambda: compiled(*args), repeats)
        row["forward_ms"], row["forward_min_ms"] = timing["median_ms"], timing["min_ms"]
        row["forward_images_per_s"] = round(batch * 1e3 / timing["median_ms"], 1)
        memory = _program_memory(compiled)
        row["forward_temp_mb"] = None if memory is None else memory["temp_mb"]
        del args
    compiled, compile_s = bench.train_step(variant, batch, device)
    params, rest = bench.state(device)
    state = [params, rest, jax.device_put(bench.tx.init(params), device)]
    del params, rest

    def run():
        state[0], state[1], state[2], loss, _ = compiled(*state, x)
        return loss

    row["train_compile_s"] = compile_s
    timing = _time_ms(run, repeats)
    row["train_step_ms"], row["train_step_min_ms"] = timing["median_ms"], timing["min_ms"]
    row["train_images_per_s"] = round(batch * 1e3 / timing["median_ms"], 1)
    row["loss_finite"] = bool(np.isfinite(float(run())))
    memory = _program_memory(compiled)
    row["train_memory"] = memory
    row["train_temp_mb"] = None if memory is None else memory["temp_mb"]
    row["peak_device_mb"] = _peak_mb(device)  # the process's peak so far (the device allocator's)
    row["repeats"] = repeats
    return row


def _variants(bench: ModelBench) -> dict[str, dict]:
    """Each speed field's alternatives to the device's choice (bench.base), named FIELD=VALUE."""
    base = bench.base
    out = {f"hand_vjp={not base['hand_vjp']}": {"hand_vjp": not base["hand_vjp"]}}
    # In the order paper_variants runs them: the likelier GPU defaults first.
    for remat in (False, (0,)):
        if remat != base["remat"]:
            out[f"remat={remat}"] = {"remat": remat}
    out[f"fused_expansion={not base['fused_expansion']}"] = {"fused_expansion": not base["fused_expansion"]}
    if base["remat"] is not True:
        out["remat=True"] = {"remat": True}
    for tile in (512, 8192):
        if tile != base["fused_tile"]:
            out[f"fused_tile={tile}"] = {"fused_tile": tile}
    return out


def _run_variants(check: Check, names: list[str], variants: dict[str, dict], batches: tuple[int, ...]) -> dict:
    """Rows of `names` at `batches` into the section's live record; an item is skipped when the budget left is
    shorter than the last item took."""
    bench = _bench(check)
    last_s = 0.0
    results: dict[str, dict] = {}
    errors: dict[str, str] = {}
    skipped: list[str] = []
    record = check.current
    record.update(config=bench.name, overrides=bench.overrides, baseline=bench.base, device=str(_device()))
    record.update(results=results, errors=errors, skipped=skipped)
    for name in names:
        variant = variants[name]
        forward = name == "baseline" or "fused_expansion" in variant or "fused_tile" in variant
        for batch in batches:
            if check.remaining() <= last_s:
                skipped.append(f"{name} B={batch}")
                continue
            t = time.perf_counter()
            try:
                results.setdefault(name, {})[str(batch)] = _bench_row(check, bench, variant, batch, forward=forward)
                row = results[name][str(batch)]
                check.log(
                    f"  {name} B={batch}: train {row['train_step_ms']} ms (compile {row['train_compile_s']} s)"
                    + (f", forward {row['forward_ms']} ms" if "forward_ms" in row else "")
                    + f", temp {row['train_temp_mb']} MB, peak {row['peak_device_mb']} MB"
                )
            except Exception as error:  # noqa: BLE001 - an out-of-memory variant is a result too
                errors[f"{name} B={batch}"] = f"{type(error).__name__}: {error}"[:1000]
                check.log(f"  {name} B={batch}: {errors[f'{name} B={batch}'][:200]}")
            last_s = time.perf_counter() - t
            check.write()
        if name != "baseline":
            bench.drop(variant)
    return record


def section_paper(check: Check) -> dict:
    bench = _bench(check)
    variants = {"baseline": {}, **_variants(bench)}
    names = ["baseline", f"hand_vjp={not bench.base['hand_vjp']}"]
    check.cache["variants"] = variants
    return _run_variants(check, names, variants, check.sizes.batches)


def section_paper_variants(check: Check) -> dict:
    bench = _bench(check)
    variants = check.cache.get("variants") or {"baseline": {}, **_variants(bench)}
    names = [n for n in variants if n != "baseline" and not n.startswith("hand_vjp")]
    if check.sizes.variants is not None:
        names = [n for n in names if n in check.sizes.variants]
    # The largest batch only: one compile per variant.
    record = _run_variants(check, names, variants, check.sizes.batches[-1:])
    record["variants"] = names
    if not names:
        record["note"] = f"no variants at size {check.sizes.name}"
    return record


def _one_gather_bilinear(image, row, col):
    """`gather.bilinear_rc` as one gather of the four taps and a weighted sum over them (the form XLA:CPU runs
    slowly: docs/performance.md#slow-reduce-fusion)."""
    height, width, channels = image.shape
    row = jnp.clip(row, -1.0, float(height))
    col = jnp.clip(col, -1.0, float(width))
    r0, c0 = jnp.floor(row), jnp.floor(col)
    fr, fc = row - r0, col - c0
    r0, c0 = r0.astype(jnp.int32), c0.astype(jnp.int32)
    rows = jnp.stack([r0, r0, r0 + 1, r0 + 1], -1)
    cols = jnp.stack([c0, c0 + 1, c0, c0 + 1], -1)
    w = jnp.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], -1)
    valid = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    index = jnp.clip(rows, 0, height - 1) * width + jnp.clip(cols, 0, width - 1)
    taps = image.reshape(height * width, channels)[index]  # (..., 4, C)
    return (taps * jnp.where(valid, w, 0.0)[..., None]).sum(-2)


def _polar_coords(xi):
    r, cos_sin = sampling._polar_axes(xi, image_size=64)
    return sampling.grid_to_pixels(r[:, None] * cos_sin[None, :, 0]), sampling.grid_to_pixels(
        r[:, None] * cos_sin[None, :, 1]
    )


def _time_forms(forms: dict, args: tuple, loss, repeats: int) -> dict:
    """Forward and forward + backward (the gradient of loss(output) in the first argument) medians of each
    formulation, and its largest difference from the first one's output."""
    row, ref = {}, None
    for name, fn in forms.items():
        fwd = jax.jit(fn)
        grad = jax.jit(jax.grad(lambda *a, fn=fn: loss(fn(*a))))
        value = np.asarray(fwd(*args))
        ref = value if ref is None else ref
        row[name] = {
            "forward_ms": _time_ms(lambda f=fwd: f(*args), repeats)["median_ms"],
            "forward_backward_ms": _time_ms(lambda g=grad: g(*args), repeats)["median_ms"],
            "max_abs_diff": float(np.abs(value - ref).max()),
        }
    return row


def section_formulations(check: Check) -> dict:
    device = _device()
    repeats = max(check.sizes.repeats, 5)
    out: dict[str, Any] = {"device": str(device), "repeats": repeats}
    rng = np.random.default_rng(0)
    polar = {
        "four_gathers": lambda im, xi: jax.vmap(lambda i, x: sampling.sample_polar(i, x, impl="xla"))(im, xi),
        "one_gather_sum": lambda im, xi: jax.vmap(lambda i, x: _one_gather_bilinear(i, *_polar_coords(x)))(im, xi),
    }
    if _is_cpu(device) and native.status().ok:
        polar["native_kernel"] = lambda im, xi: jax.vmap(lambda i, x: sampling.sample_polar(i, x, impl="native"))(
            im, xi
        )
        native_note = None
    else:
        native_note = "n/a: the kernel is XLA:CPU only" if not _is_cpu(device) else native.status().reason
    means = {
        "four_gathers_scatter_vjp": lambda f, t: jax.vmap(knn.unproject)(f, t),
        "one_gather_mean_autodiff": lambda f, t: jax.vmap(lambda a, b: a[b].mean(1))(f, t),
    }
    with jax.default_device(device):
        for batch in check.sizes.gather_batches:
            images = jnp.asarray(rng.uniform(size=(batch, 64, 64, 3)).astype(np.float32))
            xis = jnp.linspace(0.0, 1.0, batch, dtype=jnp.float32)
            weights = jnp.asarray(rng.normal(size=(batch, 400, 256, 3)).astype(np.float32))
            row = _time_forms(polar, (images, xis), lambda y, w=weights: jnp.sum(y * w), repeats)
            if native_note:
                row["native_kernel"] = native_note
            out[f"polar_gather_b{batch}"] = row
            channels = check.sizes.gather_channels
            feats = jnp.asarray(rng.normal(size=(batch, 102400, channels)).astype(np.float32))
            row = _time_forms(means, (feats, jax.vmap(knn.knn_table)(xis)), lambda y: jnp.sum(y**2), repeats)
            out[f"knn_mean_b{batch}"] = {"channels": channels, **row}
    return out


def _source(check: Check):
    from darswin_jax import data

    if "source" not in check.cache:
        t = time.perf_counter()
        check.cache["source"] = data.open_source(
            None, count=check.sizes.panoramas, height=check.sizes.panorama_height, progress=False
        )
        check.cache["source_s"] = round(time.perf_counter() - t, 1)
    return check.cache["source"]


def _loader(check: Check, batch: int, workers: int, seed: int = 0):
    from darswin_jax import data

    return data.Loader(
        _source(check), split="train", batch_size=batch, xi_range="medium", seed=seed, workers=workers,
        augment=DEFAULT.augment, render_size=check.sizes.render_size,
    )  # fmt: skip


def section_loader(check: Check) -> dict:
    batch = check.sizes.recipe_batch
    source = _source(check)
    rates = {}
    for workers in sorted({2, os.cpu_count() or 1}, reverse=True):
        with _loader(check, batch, workers) as loader:
            next(loader)  # the threads start
            t = time.perf_counter()
            for _ in range(check.sizes.loader_batches):
                next(loader)
            rates[str(workers)] = round(check.sizes.loader_batches * batch / (time.perf_counter() - t), 1)
    return {
        "images_per_s": rates[str(max(int(k) for k in rates))],
        "images_per_s_by_workers": rates,
        "batch": batch,
        "batches": check.sizes.loader_batches,
        "render_size": check.sizes.render_size,
        "panoramas": len(source),
        "panorama_height": check.sizes.panorama_height,
        "scene_generation_s": check.cache.get("source_s"),
    }


def section_default_recipe(check: Check) -> dict:
    from darswin_jax.train.inference import data_mesh
    from darswin_jax.train.loop import Trainer

    recipe, sizes = DEFAULT, check.sizes
    steps, batch = sizes.recipe_steps, sizes.recipe_batch
    repeats = sizes.repeats
    warm = 2 + repeats  # the compiling step, then the step alone on one batch: a warm-up call and the repeats
    devices = jax.local_devices()
    n = max(d for d in range(1, len(devices) + 1) if batch % d == 0)  # data parallel over what divides the batch
    model, config = build_model("darswin-unet", recipe.config, dict(sizes.recipe_overrides), seed=0)
    total = warm + steps
    trainer = Trainer(
        model, "darswin-unet", config, max_steps=total, base_lr=recipe.lr, optimizer=recipe.optimizer,
        warmup_steps=min(recipe.warmup_steps, total // 10), mesh=data_mesh(devices[:n]),
    )  # fmt: skip
    del model
    with backend.use(backend.mesh_platform(trainer.mesh)):
        formulations = {name: config.speed_option(name) for name in backend.MODEL_FIELDS}
    losses: dict[int, float] = {}
    wait, done, stopped = 0.0, 0, None
    with _loader(check, batch, os.cpu_count() or 2, seed=1) as loader:
        t = time.perf_counter()
        losses[1] = float(trainer.step(next(loader)))  # compiles
        compile_s = time.perf_counter() - t
        fixed = next(loader)
        step_timing = _time_ms(lambda: trainer.step(fixed), repeats)
        loss = None
        t = time.perf_counter()
        for i in range(warm + 1, total + 1):
            w = time.perf_counter()
            data = next(loader)
            wait += time.perf_counter() - w
            loss = trainer.step(data)
            done += 1
            if i % 50 == 0 or i == total:
                losses[i] = float(loss)  # a host sync only here
            if check.remaining() <= 0 and i < total:
                stopped = f"stopped after {done} of {steps} loop steps: the budget was spent"
                break
        if loss is not None:
            losses[warm + done] = float(loss)
        loop_s = time.perf_counter() - t
    return {
        "config": recipe.config,
        "overrides": sizes.recipe_overrides,
        "formulations": formulations,
        "optimizer": recipe.optimizer,
        "lr": recipe.lr,
        "batch": batch,
        "devices": n,
        "pretraining": "none (from scratch: DEFAULT's init_from='auto' pre-training is not part of the check)",
        "compile_s": round(compile_s, 1),
        "step_ms": step_timing["median_ms"],
        "step_images_per_s": round(batch * 1e3 / step_timing["median_ms"], 1),
        "steps": done,
        "steps_total": warm + done,
        "loop_s": round(loop_s, 2),
        "images_per_s": round(done * batch / loop_s, 1) if done and loop_s > 0 else None,
        "data_wait_fraction": round(wait / loop_s, 3) if done and loop_s > 0 else None,
        "losses": {str(k): round(v, 5) for k, v in sorted(losses.items())},
        "loss_finite": all(np.isfinite(v) for v in losses.values()),
        **({"note": stopped} if stopped else {}),
    }


SECTION_FUNCTIONS = {
    "environment": section_environment,
    "tests": section_tests,
    "parity": section_parity,
    "paper": section_paper,
    "formulations": section_formulations,
    "loader": section_loader,
    "default_recipe": section_default_recipe,
    "paper_variants": section_paper_variants,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, type=pathlib.Path, help="folder for gpu_check.json and the log")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--small", action="store_true", help="the smallest sizes (default where the device is a CPU)")
    size.add_argument("--full", action="store_true", help="the full sizes even on a CPU")
    parser.add_argument("--budget-s", type=float, default=480.0, help="skip the sections left after this (480)")
    parser.add_argument(
        "--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="run only these (in the fixed order)"
    )
    args = parser.parse_args(argv)
    if args.budget_s <= 0:
        parser.error("--budget-s must be positive")
    args.out.mkdir(parents=True, exist_ok=True)
    small = args.small or (not args.full and _is_cpu(_device()))
    check = Check(args.out, args.budget_s, SMALL if small else FULL, argv)
    for name in SECTIONS:
        if name in args.sections:
            check.run(name, SECTION_FUNCTIONS[name])
        else:
            check.result["sections"][name] = {"status": "skipped", "note": "not asked for (--sections)"}
    check.write()
    statuses = {name: s["status"] for name, s in check.result["sections"].items()}
    check.log(f"done in {check.elapsed():.0f} s: {statuses}; {args.out / 'gpu_check.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
