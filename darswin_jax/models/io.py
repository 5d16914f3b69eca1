"""A model directory: building a named model, and saving or loading it as run.json + orbax checkpoints.

Below both training and evaluation: `train.loop` writes this layout, `train.evaluate` / `train.predict` and
`models.load_model` read it, and `models.convert` writes converted published weights in it.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable
from typing import Any

import jax
from flax import nnx

from darswin_jax import knn
from darswin_jax.checkpoint import Checkpointer
from darswin_jax.models.config import ModelConfig, get_config
from darswin_jax.models.darswin_unet import DarSwinUnet
from darswin_jax.rundir import RunConfig, checkpoint_dir, load_run_config, resolve_workdir

__all__ = ["MODELS", "build_model", "knn_tables", "load_model", "load_run", "save_model"]


def _darswin_unet(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
    config = get_config(config_name, **overrides)
    return DarSwinUnet(config, rngs=rngs), config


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
    """(B,) ξ (or a lens batch with fields of shape (B,)) → (B, image_size², 4) int32 unprojection tables for the
    model: the k-NN tables, or the polar cells of `config.unproject="cell"` (None for models without an
    unprojection step). A lens without parameters (`lens.Equidistant()`, ...) is one lens for every image: its
    one table comes back as (1, image_size², 4), for the caller to broadcast.

    Pure and jit-able: computed inside the jitted step so no table crosses from the host.
    """
    if not MODELS[model_name][1]:
        return None

    def one(x: jax.Array) -> jax.Array:
        if config.unproject == "cell":
            return knn.cell_table(x, image_size=config.image_size, **config.grid_options())
        return knn.knn_table(x, k=4, image_size=config.image_size, **config.grid_options())

    if not jax.tree.leaves(xi):  # nothing to map over
        return one(xi)[None]
    return jax.vmap(one)(xi)


def load_run(workdir: str | os.PathLike | None, *, step: int | None = None) -> tuple[nnx.Module, Any, RunConfig, int]:
    """Rebuild the model of a run from its checkpoint (the latest, or `step`), in eval mode.

    → (model, model_config, run_config, step). FileNotFoundError for a missing workdir or checkpoint.
    """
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


def _overrides(config: ModelConfig, base: str) -> dict:
    base_cfg = get_config(base)
    out = {}
    for field in config.__dataclass_fields__:
        value = getattr(config, field)
        if value != getattr(base_cfg, field):
            out[field] = list(value) if isinstance(value, tuple) else value
    return out


def save_model(
    model: DarSwinUnet,
    workdir: str | pathlib.Path,
    *,
    base: str = "paper",
    step: int = 0,
    meta: dict | None = None,
) -> pathlib.Path:
    """Write `model` as a training-run workdir: <workdir>/run.json and <workdir>/checkpoints/<step> (orbax item
    "model" = {"params": nnx.Param state, "rest": everything else}), the layout `load_run` restores."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    run = RunConfig(xi_range=(0.0, 1.0), model="darswin-unet", config=base, overrides=_overrides(model.config, base))
    (workdir / "run.json").write_text(json.dumps(run.to_json(), indent=2) + "\n")
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(workdir)) as ck:
        ck.save(step, {"model": {"params": params, "rest": rest}}, {"step": step, **(meta or {})})
    return workdir


def load_model(workdir: str | pathlib.Path, *, step: int | None = None) -> DarSwinUnet:
    """The model of a workdir written by `save_model` or by training, in eval mode."""
    return load_run(workdir, step=step)[0]
