"""A training run on disk: its configuration, its workdir layout, and rebuilding its model from a checkpoint.

Workdir layout (written by `darswin_jax.train.loop.train`):
    <workdir>/run.json          the RunConfig (model, config, overrides, ξ range, data, steps, ...)
    <workdir>/checkpoints/<step>/   orbax checkpoints (items "model", "opt"; JSON "meta")
    <workdir>/metrics.jsonl, metrics.csv   the training log (one row per logged step, validation δ1)
    <workdir>/eval/             evaluate.py's metrics.csv, metrics.json and plots
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
from flax import nnx

from darswin_jax._atomic import atomic_path
from darswin_jax.metrics import SILOG_LAMBDA

__all__ = [
    "MODELS",
    "RunConfig",
    "build_model",
    "checkpoint_dir",
    "default_workdir",
    "knn_tables",
    "load_run",
    "resolve_workdir",
]

RUNS_DIR = pathlib.Path("runs")
LATEST = "latest"


@dataclasses.dataclass
class RunConfig:
    """Everything that defines a training run; saved as <workdir>/run.json."""

    xi_range: tuple[float, float]
    band: str | None = None  # the named ξ band, when the range came from one
    model: str = "darswin-unet"
    config: str = "tiny"
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    data: str | None = None  # None: the built-in procedural scenes
    steps: int = 300
    epochs: int | None = None  # when set, steps = epochs × batches per epoch (resolved when training starts)
    batch_size: int = 8
    seed: int = 0
    base_lr: float = 0.01
    optimizer: str = "sgd"  # "sgd" (published) or "adamw"
    warmup_steps: int = 0  # linear warm-up before the poly decay (0: the published schedule)
    weight_decay: float = 1e-4
    silog_lambda: float = SILOG_LAMBDA  # λ of the training loss (the published value; metrics always use it)
    checkpoint_every: int = 100
    keep: int = 3
    log_every: int = 10
    val_every: int = 100
    val_images: int = 16
    data_options: dict[str, Any] = dataclasses.field(default_factory=dict)  # open_source options
    loader_options: dict[str, Any] = dataclasses.field(default_factory=dict)  # Loader / test_set render options

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["xi_range"] = list(self.xi_range)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        d["xi_range"] = tuple(float(v) for v in d["xi_range"])
        return cls(**d)


def _darswin_unet(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
    from darswin_jax import models

    config = models.get_config(config_name, **overrides)
    return models.DarSwinUnet(config, rngs=rngs), config


# Model name → (builder, needs a k-NN table). The Cartesian baselines join here.
MODELS: dict[str, tuple[Callable[[str, dict[str, Any], nnx.Rngs], tuple[nnx.Module, Any]], bool]] = {
    "darswin-unet": (_darswin_unet, True),
}


def build_model(name: str, config_name: str, overrides: dict[str, Any], *, seed: int) -> tuple[nnx.Module, Any]:
    """The named model with the named config and field overrides, initialised from `seed`. → (model, config)."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    builder, _ = MODELS[name]
    return builder(config_name, dict(overrides), nnx.Rngs(params=seed, dropout=seed + 1))


def knn_tables(model_name: str, config: Any, xi: jax.Array) -> jax.Array | None:
    """(B,) ξ → (B, image_size², 4) int32 k-NN tables for the model (None for models without a k-NN step).

    Pure and jit-able: computed inside the jitted step so no table crosses from the host.
    """
    if not MODELS[model_name][1]:
        return None
    from darswin_jax import knn

    def one(x: jax.Array) -> jax.Array:
        return knn.knn_table(x, k=4, image_size=config.image_size, **config.grid_options())

    return jax.vmap(one)(xi)


def checkpoint_dir(workdir: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(workdir) / "checkpoints"


def default_workdir(model: str, band: str | None, xi_range: tuple[float, float]) -> pathlib.Path:
    """runs/<model>-<band>-<UTC time>, e.g. runs/darswin-unet-medium-20261212-171500."""
    tag = band if band else f"xi{xi_range[0]:g}-{xi_range[1]:g}"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    path = RUNS_DIR / f"{model}-{tag}-{stamp}"
    n = 1
    while path.exists():
        path = RUNS_DIR / f"{model}-{tag}-{stamp}-{n}"
        n += 1
    return path


def point_latest(workdir: pathlib.Path) -> None:
    """Make <parent>/latest a relative symlink to `workdir` (atomically: a temporary link renamed over it)."""
    with atomic_path(workdir.parent / LATEST) as tmp:
        tmp.symlink_to(workdir.name)


def resolve_workdir(workdir: str | os.PathLike | None) -> pathlib.Path:
    """The workdir given, or runs/latest; FileNotFoundError when it is not a training run."""
    path = pathlib.Path(workdir) if workdir is not None else RUNS_DIR / LATEST
    if not path.exists():
        hint = " (train one first: python train.py --xi-band medium)" if workdir is None else ""
        raise FileNotFoundError(f"workdir {path} does not exist{hint}")
    if not (path / "run.json").is_file():
        raise FileNotFoundError(f"{path} is not a training run: it has no run.json")
    return path.resolve()


def load_run_config(workdir: pathlib.Path) -> RunConfig:
    with open(workdir / "run.json") as f:
        return RunConfig.from_json(json.load(f))


def load_run(workdir: str | os.PathLike | None, *, step: int | None = None) -> tuple[nnx.Module, Any, RunConfig, int]:
    """Rebuild the model of a run from its checkpoint (the latest, or `step`), in eval mode.

    → (model, model_config, run_config, step). FileNotFoundError for a missing workdir or checkpoint.
    """
    from darswin_jax.train.checkpoint import Checkpointer

    path = resolve_workdir(workdir)
    run = load_run_config(path)
    ckdir = checkpoint_dir(path)
    if not ckdir.is_dir():
        raise FileNotFoundError(f"{path} has no checkpoints/ folder (was training stopped before its first save?)")
    model, config = build_model(run.model, run.config, run.overrides, seed=run.seed)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(ckdir) as ck:
        restored, meta = ck.restore({"model": {"params": params, "rest": rest}}, step=step)
    model = nnx.merge(graphdef, restored["model"]["params"], restored["model"]["rest"])
    model.eval()
    return model, config, run, int(meta["step"])
