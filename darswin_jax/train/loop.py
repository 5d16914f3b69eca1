"""The training loop: a jitted, data-parallel optimiser step on the split NNX model, checkpoints, logs, validation.

The step is a pure function of (params, rest, opt_state, batch) after `nnx.split`, compiled once with its state
buffers donated. Data parallelism uses `jax.sharding`: the batch is sharded over a 1-D 'data' mesh of all devices
(of all processes, after `jax.distributed.initialize()`), the state is replicated, and XLA inserts the gradient
all-reduce. k-NN tables are computed inside the step from the batch's ξ.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import pathlib
import signal
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from darswin_jax import backend, lens
from darswin_jax._memory import release_unused_memory
from darswin_jax._progress import Progress
from darswin_jax.checkpoint import Checkpointer, latest_checkpoint_step
from darswin_jax.models.io import build_model, init_from_pretrained, model_task
from darswin_jax.rundir import RunConfig, checkpoint_dir, run_lock
from darswin_jax.train.inference import BATCH_KEYS, ModelSpec, Predictor, data_mesh, evaluate_batches, forward
from darswin_jax.train.lens_estimation import estimate_batches
from darswin_jax.train.losses import SILOG_LAMBDA, silog_loss
from darswin_jax.train.optim import make_optimizer, make_schedule

__all__ = ["Trainer", "check_workdir", "train"]

CLASS_BATCH_KEYS = ("image", "xi", "label")
LENS_BATCH_KEYS = ("image", "xi")  # the lens estimator's: xi is its target, the equivalent unified ξ
# The batch entries each task trains and validates on (models.io.model_task).
TASK_BATCH_KEYS = {"depth": BATCH_KEYS, "classify": CLASS_BATCH_KEYS, "lens": LENS_BATCH_KEYS}


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """The static part of the compiled train step: the model's, plus the optimiser's hyper-parameters."""

    model: ModelSpec
    max_steps: int
    base_lr: float
    optimizer_name: str = "sgd"
    warmup_steps: int = 0
    weight_decay: float = 1e-4
    silog_lambda: float = SILOG_LAMBDA
    # "depth" (SILog on depth maps), "classify" (cross-entropy on labels: pre-training) or "lens" (L1 on the
    # equivalent unified ξ: the lens estimator)
    task: str = "depth"

    def optimizer(self) -> optax.GradientTransformation:
        return make_optimizer(
            self.max_steps,
            base_lr=self.base_lr,
            optimizer=self.optimizer_name,
            warmup_steps=self.warmup_steps,
            weight_decay=self.weight_decay,
        )


@functools.partial(jax.jit, static_argnames="spec", donate_argnums=(0, 1, 2))
def _train_step(params: Any, rest: Any, opt_state: Any, batch: dict[str, jax.Array], *, spec: StepSpec):
    """One optimiser step: (params, rest, opt_state, batch) → (params, rest, opt_state, loss); state replicated."""

    def loss_fn(p):
        # The lens estimator is given no lens: its target must not reach it as an input.
        given = jax.numpy.zeros_like(batch["xi"]) if spec.task == "lens" else batch["xi"]
        model, pred = forward(spec.model, spec.model.graphdef, p, rest, batch["image"], given)
        new_rest = nnx.split(model, nnx.Param, ...)[2]
        if spec.task == "lens":
            return jax.numpy.mean(jax.numpy.abs(pred - batch["xi"])), new_rest
        if spec.task == "classify":
            return optax.softmax_cross_entropy_with_integer_labels(pred, batch["label"]).mean(), new_rest
        return silog_loss(pred, batch["depth"], batch["mask"], lam=spec.silog_lambda), new_rest

    with backend.use(backend.mesh_platform(spec.model.mesh)):  # the formulations of the platform it runs on
        (loss, new_rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = spec.optimizer().update(grads, opt_state, params)
    out = (optax.apply_updates(params, updates), new_rest, opt_state, loss)
    return jax.lax.with_sharding_constraint(out, NamedSharding(spec.model.mesh, P()))


class Trainer(Predictor):
    """The compiled train step of one model on one mesh, beside the `Predictor`'s eval-mode prediction, and its
    state (params, rest, opt_state).

    The state lives replicated on the mesh; `step(batch)` advances it by one step of `make_optimizer(max_steps,
    base_lr=..., optimizer=..., warmup_steps=..., weight_decay=...)` and returns the loss (a device scalar).
    with_optimizer=False builds a Trainer without optimiser state (a `Predictor` is the plain way to predict).
    release_memory: see `Predictor`.
    """

    def __init__(
        self,
        model: nnx.Module,
        model_name: str,
        model_config: Any,
        *,
        max_steps: int = 1,
        base_lr: float = 0.01,
        optimizer: str = "sgd",
        warmup_steps: int = 0,
        weight_decay: float = 1e-4,
        silog_lambda: float = SILOG_LAMBDA,
        mesh: jax.sharding.Mesh | None = None,
        predict_batch: int = 8,
        with_optimizer: bool = True,
        release_memory: bool | None = None,
    ):
        super().__init__(
            model, model_name, model_config, mesh=mesh, predict_batch=predict_batch, release_memory=release_memory
        )
        self.spec = StepSpec(
            self.model_spec, int(max_steps), float(base_lr), optimizer, int(warmup_steps), float(weight_decay),
            float(silog_lambda), model_task(model_name),
        )  # fmt: skip
        self.batch_keys = TASK_BATCH_KEYS[self.spec.task]
        self.with_optimizer = with_optimizer
        # The optimiser state is created on first use (`opt_state`), after the training step is compiled: the
        # compiler's working memory and the state (340 MB of momentum for the paper model) are then never held at
        # the same time. Evaluation needs none.
        self._opt = None
        self._compiled_steps: dict[tuple, Any] = {}  # per batch signature

    @property
    def opt_state(self) -> Any:
        """The optimiser state (replicated), initialised on first use."""
        self._require_optimizer()
        if self._opt is None:
            self._opt = jax.device_put(self.spec.optimizer().init(self.params), self.replicated)
            if self.release_memory:
                release_unused_memory()  # the initialiser's temporaries
        return self._opt

    @opt_state.setter
    def opt_state(self, value: Any) -> None:
        self._opt = value

    def _require_optimizer(self) -> None:
        if not self.with_optimizer:
            raise RuntimeError("this Trainer was built with with_optimizer=False (predict only)")

    def _opt_or_shapes(self) -> Any:
        """The optimiser state if it exists, else its shapes, dtypes and shardings (without creating it)."""
        if self._opt is not None:
            return self._opt
        shapes = jax.eval_shape(self.spec.optimizer().init, self.params)
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=self.replicated), shapes)

    def _compile_step(self, batch: dict[str, jax.Array]):
        """Compile the training step for this batch's shapes (ahead of time, against the optimiser state's shapes
        when it does not exist yet), then give the compiler's freed heap back to the OS (with release_memory)."""
        compiled = _train_step.lower(self.params, self.rest, self._opt_or_shapes(), batch, spec=self.spec).compile()
        if self.release_memory:
            release_unused_memory()
        return compiled

    def step(self, batch: dict[str, np.ndarray]) -> jax.Array:
        self._require_optimizer()
        batch = self.shard(batch, keys=self.batch_keys)
        signature = tuple(
            (k, jax.tree.structure(v), tuple((x.shape, x.dtype) for x in jax.tree.leaves(v)))
            for k, v in sorted(batch.items())
        )
        if signature not in self._compiled_steps:
            self._compiled_steps[signature] = self._compile_step(batch)
        self.params, self.rest, self.opt_state, loss = self._compiled_steps[signature](
            self.params, self.rest, self.opt_state, batch
        )
        return loss

    def items(self) -> dict[str, Any]:
        """The checkpoint items: "model" (params and rest) and "opt" (None for a predict-only Trainer)."""
        opt = self.opt_state if self.with_optimizer else None
        return {"model": {"params": self.params, "rest": self.rest}, "opt": opt}

    def templates(self) -> dict[str, Any]:
        """`items()`' structure, shapes, dtypes and shardings (checkpoint restore targets), without creating the
        optimiser state."""
        opt = self._opt_or_shapes() if self.with_optimizer else None
        return {"model": {"params": self.params, "rest": self.rest}, "opt": opt}

    def load_items(self, items: dict[str, Any]) -> None:
        self.params = items["model"]["params"]
        self.rest = items["model"]["rest"]
        self.opt_state = items["opt"]


class RunLog:
    """metrics.jsonl (every record) and metrics.csv (fixed columns) in the workdir; resuming drops rows after the
    resumed step, so a crash between a checkpoint and the kill leaves no duplicates."""

    COLUMNS = ("step", "loss", "lr", "images_per_s", "elapsed_s", "val_delta1", "val_abs_rel")
    CLASS_COLUMNS = ("step", "loss", "lr", "images_per_s", "elapsed_s", "val_top1", "val_loss")  # pre-training
    LENS_COLUMNS = ("step", "loss", "lr", "images_per_s", "elapsed_s", "val_xi_mae", "val_radius_px")  # estimator

    def __init__(
        self, workdir: pathlib.Path, *, start_step: int, enabled: bool = True, columns: tuple[str, ...] = COLUMNS
    ):
        self.columns = columns
        self.jsonl = workdir / "metrics.jsonl"
        self.csv = workdir / "metrics.csv"
        self.enabled = enabled  # only process 0 of a multi-host run writes
        self.last_elapsed_s = 0.0  # elapsed_s of the last row kept (a resumed run's time so far)
        if not enabled:
            return
        rows = []
        if start_step > 0 and self.jsonl.exists():
            rows = [json.loads(line) for line in self.jsonl.read_text().splitlines() if line.strip()]
            rows = [r for r in rows if r.get("step", 0) <= start_step]
        self.last_elapsed_s = next((float(r["elapsed_s"]) for r in reversed(rows) if "elapsed_s" in r), 0.0)
        with open(self.jsonl, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows)
        with open(self.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, self.columns, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(record) + "\n")
        with open(self.csv, "a", newline="") as f:
            csv.DictWriter(f, self.columns, extrasaction="ignore").writerow(record)


class _StopOnSignal:
    """SIGINT / SIGTERM set a flag that the loop checks after each step (a second SIGINT aborts at once)."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.received = signum
        print(
            f"\nreceived {signal.Signals(signum).name}: saving a checkpoint after this step, then stopping "
            "(Ctrl-C again to abort without saving)",
            file=sys.stderr,
        )

    def __enter__(self) -> _StopOnSignal:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread: no handlers, the loop still works
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._previous.items():
            signal.signal(sig, old)


def _info(msg: str) -> None:
    if jax.process_index() == 0:
        print(msg, flush=True)


def _open_data(
    run: RunConfig, *, batch_size: int, progress: bool = True
) -> tuple[Any, Any, list[dict[str, np.ndarray]]]:
    """The training loader (this process's share of each batch) and a small fixed validation set: the first
    run.val_images fisheyes of the held-out (test) split, ξ drawn in the training band, yaw 0, no augmentation.

    Every process uses the same seed and takes its shard of each global batch (`batch_size` = the per-process
    share), so the processes' shards together are the single-process run's batches."""
    from darswin_jax import data
    from darswin_jax.data.procedural import TRAIN_STYLES

    task = model_task(run.model)
    classify = task == "classify"
    opener = data.open_class_source if classify else data.open_source
    if run.data is None and run.data_options.get("style") not in TRAIN_STYLES:
        raise ValueError(
            f"built-in scene style {run.data_options.get('style')!r} is not a training style (choose one of "
            f"{', '.join(TRAIN_STYLES)}): the held-out style is for evaluation only (evaluate.py --scenes heldout)"
        )
    source = opener(run.data, **{"progress": progress, **run.data_options})
    n_train, batch = len(source.split_indices("train")), batch_size * jax.process_count()
    if n_train < batch:
        where = "--panoramas" if run.data is None else "a --data folder with more panoramas"
        raise ValueError(
            f"the training split has {n_train} panoramas, fewer than one batch of {batch}: pass --batch-size "
            f"{n_train} or less, or more panoramas ({where})"
        )
    loader = data.Loader(
        source,
        split="train",
        batch_size=batch_size,
        xi_range=run.xi_range,
        lens_family=run.lens_family,
        seed=run.seed,
        shard=(jax.process_index(), jax.process_count()),
        **run.loader_options,
    )
    val_batches: list[dict[str, np.ndarray]] = []
    if getattr(source, "native", False):  # a fisheye folder: the first test images of each camera, one lens family each
        if run.val_images > 0 and jax.process_count() == 1:
            render = {k: v for k, v in run.loader_options.items() if k in ("size", "fov_deg", "max_depth")}
            groups = data.native_batches(source, "test", batch_size=batch_size, limit=run.val_images, **render)
            val_batches = [{k: b[k] for k in BATCH_KEYS} for batches in groups.values() for b in batches]
        return source, loader, val_batches
    # Validation gathers predictions to the host, which a multi-host array does not allow: single process only.
    if run.val_images > 0 and jax.process_count() == 1:
        n_test = len(source.split_indices("test"))
        n_val = min(run.val_images, n_test)
        val_loader = data.Loader(
            source,
            split="test",
            batch_size=n_val,
            xi_range=run.xi_range,
            lens_family=run.lens_family,
            seed=12345,
            epochs=1,
            prefetch=1,
            **run.loader_options,
        )
        batch = next(iter(val_loader))
        _close(val_loader)
        step = min(batch_size, n_val)
        keys = TASK_BATCH_KEYS[task]
        val_batches = [{k: _rows(batch[k], i, i + step) for k in keys} for i in range(0, n_val, step)]
    return source, loader, val_batches


def _rows(value: Any, start: int, stop: int) -> Any:
    """Rows start:stop of a batch entry: an array, or a lens batch (each field sliced; none without fields)."""
    return jax.tree.map(lambda v: np.asarray(v)[start:stop], value)


def _close(loader: Any) -> None:
    close = getattr(loader, "close", None)
    if close is not None:
        close()


def check_workdir(workdir: pathlib.Path, *, resume: bool) -> None:
    """`workdir` can take this run: with `resume` it holds a checkpoint, without it none (nothing is overwritten)."""
    have = latest_checkpoint_step(checkpoint_dir(workdir))
    if resume and have is None:
        raise FileNotFoundError(f"--resume: no checkpoint in {checkpoint_dir(workdir)}")
    if not resume and have is not None:
        raise ValueError(f"{workdir} already holds checkpoints: pass --resume to continue it, or a new --workdir")


def train(
    run: RunConfig,
    workdir: str | pathlib.Path,
    *,
    resume: bool = False,
    extend_to: int | None = None,
    devices: list[jax.Device] | None = None,
    on_step: Callable[[int, float | None], None] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train `run` in `workdir` (created if needed); with `resume`, continue from its latest checkpoint exactly, to
    the run's own last step (or, with `extend_to` N > run.steps, to N: the learning-rate schedule is refitted to N
    from the checkpoint's step on, recorded in run.json's schedule_changes).

    The process holds the folder's `rundir.run_lock` throughout: another process training into it is refused
    (RunFolderBusy). Saves a checkpoint every run.checkpoint_every steps, at the end, and on SIGINT/SIGTERM (then
    returns with interrupted=True). `on_step(step, loss_or_None)` is called after every step (for tests and tools).
    Returns a summary dict: workdir, step, steps, interrupted, signal (the number of the signal that stopped it, or
    None), last_loss, val (the last validation metrics).
    """
    from darswin_jax._writable import check_writable
    from darswin_jax.data.common import cache_dir

    workdir = pathlib.Path(workdir)
    if extend_to is not None and not resume:
        raise ValueError("--extend-to lengthens a run being resumed: use it with --resume")
    if extend_to is not None and extend_to <= run.steps:
        raise ValueError(f"--extend-to {extend_to}: the run has {run.steps} steps already; --extend-to lengthens it")
    check_writable(cache_dir(), "DARSWIN_CACHE")  # before any work: the data renders and caches go there
    with run_lock(workdir, enabled=jax.process_index() == 0):
        return _train_locked(run, workdir, resume, extend_to, devices, on_step, progress)


def _train_locked(run, workdir, resume, extend_to, devices, on_step, progress) -> dict[str, Any]:
    """`train`'s work, in the locked run folder."""
    check_workdir(workdir, resume=resume)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    if run.batch_size % n_dev:
        raise ValueError(f"--batch-size {run.batch_size} must be a multiple of the device count {n_dev}")
    local_batch = run.batch_size // jax.process_count()
    source, loader, val_batches = _open_data(run, batch_size=local_batch, progress=progress)
    if run.epochs is not None and not resume:
        run = dataclasses.replace(run, steps=run.epochs * len(loader))
    if run.steps < 1:
        raise ValueError(f"steps must be >= 1, got {run.steps}")
    ckpt = Checkpointer(checkpoint_dir(workdir), max_to_keep=run.keep, save_every=run.checkpoint_every)
    resumed_meta: dict[str, Any] = ckpt.restore_meta() if resume else {}
    if extend_to is not None:  # the optimiser is built for the new length; the restored state continues in it
        at, old_steps = int(resumed_meta["step"]), run.steps
        old_lr = float(make_schedule(old_steps, base_lr=run.base_lr, warmup_steps=run.warmup_steps)(at))
        changes = [*run.schedule_changes, {"at_step": at, "steps": int(extend_to)}]
        run = dataclasses.replace(run, steps=int(extend_to), schedule_changes=changes)
        new_lr = float(make_schedule(run.steps, base_lr=run.base_lr, warmup_steps=run.warmup_steps)(at))
        extension = (
            f"extending the run from {old_steps} to {run.steps} steps: the learning-rate schedule changes at step {at} "
            f"(poly decay refitted to {run.steps} steps, lr {old_lr:.3g} → {new_lr:.3g}; run.json's schedule_changes "
            "records it)"
        )

    model, model_config = build_model(run.model, run.config, run.overrides, seed=run.seed)
    if run.init_from is not None and not resume:  # a resumed run's checkpoint holds the weights already
        _info(init_from_pretrained(model, run.model, run.init_from))
    schedule = make_schedule(run.steps, base_lr=run.base_lr, warmup_steps=run.warmup_steps)
    trainer = Trainer(
        model,
        run.model,
        model_config,
        max_steps=run.steps,
        base_lr=run.base_lr,
        optimizer=run.optimizer,
        warmup_steps=run.warmup_steps,
        weight_decay=run.weight_decay,
        silog_lambda=run.silog_lambda,
        mesh=mesh,
    )
    del model

    start = 0
    if resume:
        items, meta = ckpt.restore(trainer.templates(), step=int(resumed_meta["step"]))
        trainer.load_items(items)
        loader.set_state(meta["loader"])
        start = int(meta["step"])
    if extend_to is not None:
        _info(extension)
    if jax.process_index() == 0:
        (workdir / "run.json").write_text(json.dumps(run.to_json(), indent=2) + "\n")
    classify = trainer.spec.task == "classify"  # a pre-training run (pretrain.py)
    estimator = trainer.spec.task == "lens"  # a lens-estimator run (train.py --task lens)
    columns = RunLog.CLASS_COLUMNS if classify else RunLog.LENS_COLUMNS if estimator else RunLog.COLUMNS
    log = RunLog(workdir, start_step=start, enabled=jax.process_index() == 0, columns=columns)

    # The run's training time so far: the checkpoint's, else (saved before it held one) its last log row's.
    elapsed_before = float(resumed_meta.get("elapsed_s", log.last_elapsed_s))

    def meta() -> dict[str, Any]:
        elapsed = round(elapsed_before + time.perf_counter() - t0, 2)
        return {"step": step, "loader": loader.get_state(), "run": run.to_json(), "elapsed_s": elapsed}

    band = f"band {run.band} " if run.band else ""
    if run.lens_family is not None:
        lenses = f"lens family {run.lens_family}"
    elif run.xi_range is None:  # a fisheye folder
        lenses = "each image's own camera"
    else:
        lenses = f"ξ {band}[{run.xi_range[0]:g}, {run.xi_range[1]:g}]"
    _info(
        f"training {run.model} (config {run.config}{', ' + str(run.overrides) if run.overrides else ''}; "
        f"{trainer.num_params():,} parameters) on {lenses}, "
        f"data: {'built-in procedural scenes' if run.data is None else run.data}\n"
        f"  steps {start}→{run.steps}, batch {run.batch_size} over {n_dev} device(s) "
        f"({jax.devices()[0].platform}), {run.optimizer} lr {run.base_lr:g}"
        + (f" (warm-up {run.warmup_steps} steps)" if run.warmup_steps else "")
        + " poly 0.9"
        + f", checkpoints every {run.checkpoint_every} "
        f"steps in {checkpoint_dir(workdir)}\n  log: {log.jsonl}"
    )

    step = start
    last_loss: float | None = None
    val: dict[str, float] = {}
    interrupted = False
    desc = "pretrain" if classify else "train lens" if estimator else "train"
    bar = Progress(run.steps, desc=desc, unit="step", initial=start, disable=not progress)
    t_log, n_log, t0 = time.perf_counter(), 0, time.perf_counter()
    lr = float(schedule(start))
    batches: Iterator[dict[str, np.ndarray]] = iter(loader)
    try:
        with _StopOnSignal() as stop:
            while step < run.steps and stop.received is None:
                loss = trainer.step(next(batches))
                step += 1
                n_log += 1
                record: dict[str, Any] | None = None
                if step % run.log_every == 0 or step == run.steps:
                    last_loss = float(loss)  # host sync only at log steps
                    if not math.isfinite(last_loss):
                        raise FloatingPointError(f"loss is {last_loss} at step {step}; stopping")
                    lr = float(schedule(step - 1))  # the rate the step just taken used; read only when logged
                    now = time.perf_counter()
                    ips = n_log * run.batch_size / max(now - t_log, 1e-9)
                    t_log, n_log = now, 0
                    record = {
                        "step": step,
                        "loss": last_loss,
                        "lr": lr,
                        "images_per_s": round(ips, 2),
                        "elapsed_s": round(elapsed_before + now - t0, 2),
                    }
                if val_batches and (step % run.val_every == 0 or step == run.steps):
                    if classify:
                        val = classify_batches(trainer, val_batches)
                        record = dict(record or {"step": step}, val_top1=val["top1"], val_loss=val["loss"])
                    elif estimator:
                        val = estimate_batches(trainer, val_batches, fov_deg=trainer.model_spec.model_config.fov_deg)
                        record = dict(record or {"step": step}, val_xi_mae=val["xi_mae"],
                                      val_radius_px=val["radius_px"])  # fmt: skip
                    else:
                        val = evaluate_batches(trainer, val_batches, median=False)  # logs δ1, AbsRel
                        record = dict(record or {"step": step}, val_delta1=val["delta1"], val_abs_rel=val["abs_rel"])
                if record is not None:
                    log.write(record)
                    bar.set_postfix(**_postfix(record, last_loss, lr))
                bar.update(1)
                if on_step is not None:
                    on_step(step, last_loss if record is not None else None)
                if step < run.steps and stop.received is None:
                    ckpt.maybe_save(step, trainer.items(), meta())
            interrupted = stop.received is not None and step < run.steps
            stop_signal = stop.received if interrupted else None
            ckpt.save(step, trainer.items(), meta())
    finally:
        bar.close()
        ckpt.close()
        _close(loader)
    if interrupted:
        _info(
            f"stopped at step {step}/{run.steps}; checkpoint saved. Continue with: "
            f"python {'pretrain.py' if classify else 'train.py'} --resume --workdir {workdir}"
        )
    else:
        _info(
            f"done: {step} steps"
            + (f", last loss {last_loss:.4f}" if last_loss is not None else "")
            + (f", validation δ1 {val['delta1']:.3f}" if "delta1" in val else "")
            + (f", validation top-1 {val['top1']:.3f}" if "top1" in val else "")
            + (f", validation ξ error {val['xi_mae']:.3f} ({val['radius_px']:.2f} px)" if "xi_mae" in val else "")
            + f"; checkpoint in {checkpoint_dir(workdir)}"
        )
    return {
        "workdir": str(workdir),
        "step": step,
        "steps": run.steps,
        "interrupted": interrupted,
        "signal": stop_signal,
        "last_loss": last_loss,
        "val": val,
    }


def classify_batches(predictor: Predictor, batches: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """Top-1 accuracy and mean cross-entropy of a classifier (eval mode) over labelled `batches`."""
    correct, losses = [], []
    for batch in batches:
        curve = batch["xi"]
        curve = curve if isinstance(curve, lens.RadialLens) else np.asarray(curve, np.float32)
        logits = np.asarray(predictor.predict(np.asarray(batch["image"]), curve), np.float64)
        labels = np.asarray(batch["label"])
        correct.append(logits.argmax(-1) == labels)
        shifted = logits - logits.max(-1, keepdims=True)
        log_p = shifted - np.log(np.exp(shifted).sum(-1, keepdims=True))
        losses.append(-log_p[np.arange(len(labels)), labels])
    return {"top1": float(np.concatenate(correct).mean()), "loss": float(np.concatenate(losses).mean())}


def _postfix(record: dict[str, Any], loss: float | None, lr: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if loss is not None:
        out["loss"] = round(loss, 4)
    out["lr"] = f"{lr:.2e}"
    if "images_per_s" in record:
        out["img/s"] = round(record["images_per_s"], 1)
    if "val_delta1" in record:
        out["val_d1"] = round(record["val_delta1"], 3)
    if "val_xi_mae" in record:
        out["val_xi"] = round(record["val_xi_mae"], 3)
    if "val_top1" in record:
        out["val_top1"] = round(record["val_top1"], 3)
    return out
