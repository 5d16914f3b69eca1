"""A model directory: building a named model, and saving or loading it as run.json + orbax checkpoints.

`init_from_pretrained` loads a pre-training run's encoder into a depth model (the published models were
initialised from classification pre-training: encoder, and the decoder's mirrored Swin stages as in Swin-Unet);
every depth model has a classifier of its encoder to pre-train (`MODELS[name].pretraining`). It also starts a
depth model from a finished depth run of the same model (every weight: fine-tuning).

Below both training and evaluation: `train.loop` writes this layout, `train.evaluate` / `train.predict` and
`models.load_model` read it, and `models.convert` writes converted published weights in it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax import knn
from darswin_jax.checkpoint import CheckpointDamaged, Checkpointer
from darswin_jax.models.baseline_config import baseline_config
from darswin_jax.models.baselines import CnnClassifier, CnnUnet, SwinClassifier, SwinUnet, UperNet
from darswin_jax.models.classifier import DarSwinClassifier
from darswin_jax.models.config import REMOVED_AT, REMOVED_FIELDS, get_config
from darswin_jax.models.darswin_unet import DarSwinUnet
from darswin_jax.models.lens_estimator import LensEstimator, estimator_config
from darswin_jax.rundir import RunConfig, checkpoint_dir, load_run_config, resolve_workdir

__all__ = [
    "CLASSIFIERS",
    "ENCODER_IRRELEVANT",
    "FINE_TUNE_IRRELEVANT",
    "MODELS",
    "ModelEntry",
    "build_model",
    "check_init_run",
    "encoder_field",
    "init_from_pretrained",
    "knn_tables",
    "load_model",
    "load_run",
    "model_config",
    "model_task",
    "require_depth_run",
    "save_model",
]


class ModelEntry(NamedTuple):
    """A named model: how to build it, whether it takes an unprojection table, its configurations, its encoder, its
    task, and the classifier that pre-trains its encoder."""

    build: Callable[[str, dict[str, Any], nnx.Rngs], tuple[nnx.Module, Any]]  # (config name, overrides, rngs)
    needs_table: bool  # called as model(image, lens, table) (True) or model(image, lens)
    config: Callable[..., Any]  # (config name, **overrides) → the validated config
    encoder: str  # the encoder's kind: a pre-trained encoder loads into a model whose encoder is of its kind
    task: str = "depth"  # "depth", "classify" (a classifier: pretrain.py) or "lens" (train.py --task lens)
    pretraining: str | None = None  # the classifier that `train.py --init-from auto` pre-trains (depth models)


def _darswin_unet(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
    config = get_config(config_name, **overrides)
    return DarSwinUnet(config, rngs=rngs), config


def _darswin_classifier(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
    config = get_config(config_name, **overrides)
    return DarSwinClassifier(config, rngs=rngs), config


def _lens_estimator(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
    config = estimator_config(config_name, **overrides)
    return LensEstimator(config, rngs=rngs), config


def _baseline(family: str, cls: type[nnx.Module], encoder: str, pretraining: str | None = None, **options: bool
              ) -> ModelEntry:  # fmt: skip
    """The registry entry of a baseline: `cls(config, **options)` with a config of `family` (docs/model.md); a
    classifier when it has no `pretraining` of its own."""

    def config(name: str, **overrides: Any) -> Any:
        return baseline_config(family, name, **overrides)

    def build(config_name: str, overrides: dict[str, Any], rngs: nnx.Rngs) -> tuple[nnx.Module, Any]:
        cfg = config(config_name, **overrides)
        return cls(cfg, rngs=rngs, **options), cfg

    task = "depth" if pretraining else "classify"
    return ModelEntry(build, False, config, encoder, task, pretraining)


# Model name → its entry. The Cartesian baselines (docs/model.md#baselines) take no table. The swin models share
# one pre-training per undistortion: swin-unet and swin-upernet start from the same cached encoder.
MODELS: dict[str, ModelEntry] = {
    "darswin-unet": ModelEntry(_darswin_unet, True, get_config, "darswin", "depth", "darswin-classifier"),
    "swin-unet": _baseline("swin", SwinUnet, "swin", "swin-classifier"),
    "swin-undis-unet": _baseline("swin", SwinUnet, "swin", "swin-undis-classifier", undistort=True),
    "swin-upernet": _baseline("swin", UperNet, "swin", "swin-classifier"),
    "swin-undis-upernet": _baseline("swin", UperNet, "swin", "swin-undis-classifier", undistort=True),
    "dat-upernet": _baseline("swin", UperNet, "dat", "dat-classifier", deformable=True),
    "cnn-unet": _baseline("cnn", CnnUnet, "cnn", "cnn-classifier"),
    # Classifiers (pretrain.py --model): an encoder, pooling and a linear head, trained on class labels.
    "darswin-classifier": ModelEntry(_darswin_classifier, False, get_config, "darswin", "classify"),
    "swin-classifier": _baseline("swin", SwinClassifier, "swin"),
    "swin-undis-classifier": _baseline("swin", SwinClassifier, "swin", undistort=True),
    "dat-classifier": _baseline("swin", SwinClassifier, "dat", deformable=True),
    "cnn-classifier": _baseline("cnn", CnnClassifier, "cnn"),
    # The lens estimator (train.py --task lens): the equivalent unified ξ from the image.
    "lens-estimator": ModelEntry(_lens_estimator, False, estimator_config, "lens-cnn", "lens"),
}
# Models trained on class labels (pretrain.py) rather than depth maps.
CLASSIFIERS = tuple(name for name, entry in MODELS.items() if entry.task == "classify")


def encoder_field(name: str) -> str:
    """The top-level field of a named model that holds its encoder (what a pre-training initialises)."""
    return "down" if _entry(name).encoder == "cnn" else "encoder"


def model_task(name: str) -> str:
    """The task of a named model: "classify" for a classifier (pre-training), "lens" for the lens estimator, else
    "depth"."""
    return MODELS[name].task if name in MODELS else "depth"


def _entry(name: str) -> ModelEntry:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    return MODELS[name]


def _current(overrides: dict[str, Any]) -> dict[str, Any]:
    """A run's overrides less its removed fields (`config.REMOVED_FIELDS`): one at its old default is dropped (old
    run.json files carry such), any other value is a ValueError."""
    out = dict(overrides)
    for field, default in REMOVED_FIELDS.items():
        if field not in out:
            continue
        value = out.pop(field)
        if (tuple(value) if isinstance(value, list) else value) != default:  # a JSON list for a tuple default
            raise ValueError(
                f"ModelConfig.{field} was removed (it measured level or worse, docs/training.md); "
                f"`git checkout {REMOVED_AT}` has it (this run sets it to {value!r})"
            )
    return out


def model_config(name: str, config_name: str, overrides: dict[str, Any]) -> Any:
    """The validated config of the named model (ValueError for an unknown model, config name or field, or a removed
    field away from its old default)."""
    return _entry(name).config(config_name, **_current(overrides))


def build_model(name: str, config_name: str, overrides: dict[str, Any], *, seed: int) -> tuple[nnx.Module, Any]:
    """The named model with the named config and field overrides (as `model_config`), initialised from `seed`.
    → (model, config)."""
    return _entry(name).build(config_name, _current(overrides), nnx.Rngs(params=seed, dropout=seed + 1))


def knn_tables(model_name: str, config: Any, lens: jax.Array) -> jax.Array | None:
    """(B,) ξ (or a lens batch with fields of shape (B,)) → (B, image_size², 4) int32 unprojection tables for the
    model: the k-NN tables, or the polar cells of `config.unproject="cell"` (None for models without an
    unprojection step). A lens without parameters (`lens.Equidistant()`, ...) is one lens for every image: its
    one table comes back as (1, image_size², 4), for the caller to broadcast.

    Pure and jit-able: computed inside the jitted step so no table crosses from the host.
    """
    if not MODELS[model_name].needs_table:
        return None

    def one(x: jax.Array) -> jax.Array:
        if config.unproject == "cell":
            return knn.cell_table(x, image_size=config.image_size, **config.grid_options())
        return knn.knn_table(x, k=4, image_size=config.image_size, **config.grid_options())

    if not jax.tree.leaves(lens):  # nothing to map over
        return one(lens)[None]
    return jax.vmap(one)(lens)


def require_depth_run(workdir: str | os.PathLike | None) -> None:
    """ValueError unless `workdir` (default runs/latest) is a depth model's run (not a pre-training run)."""
    path = resolve_workdir(workdir)
    if model_task(load_run_config(path).model) != "depth":
        raise ValueError(
            f"{path} is a pre-training (classification) run; this command needs a depth model "
            "(start one from it: python train.py --xi-band ... --init-from RUN)"
        )


def load_run(
    workdir: str | os.PathLike | None, *, step: int | None = None, fallback: bool = False
) -> tuple[nnx.Module, Any, RunConfig, int]:
    """Rebuild the model of a run from its checkpoint (the latest, or `step`), in eval mode.

    → (model, model_config, run_config, step). FileNotFoundError for a missing workdir or checkpoint;
    `checkpoint.CheckpointDamaged` for a damaged step, unless `fallback` (and no `step`): then the newest intact
    step, with a one-line warning on stderr naming the damaged ones.
    """
    path = resolve_workdir(workdir)
    run = load_run_config(path)
    ckdir = checkpoint_dir(path)
    if not ckdir.is_dir():
        raise FileNotFoundError(f"{path} has no checkpoints/ folder (was training stopped before its first save?)")
    with Checkpointer(ckdir, read_only=True) as ck:
        if step is not None:  # a damaged step fails before the model is built
            try:
                ck.verify(ck.resolve(step), ["model", "meta"])
            except CheckpointDamaged as err:
                others = ", ".join(str(s) for s in ck.all_steps() if s != step) or "none"
                raise CheckpointDamaged(
                    err.directory, step, f"{err.reason}; choose another step (the run has {others})"
                ) from None
        built = {}

        def build() -> nnx.Module:
            model, built["config"] = build_model(run.model, run.config, run.overrides, seed=run.seed)
            return model

        # Abstract: the checkpoint overwrites every array, so no random initialisation is run (or compiled).
        model = nnx.eval_shape(build)
        config = built["config"]  # the object the model's modules hold (export swaps it on each by identity)
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)
        templates = {"model": {"params": params, "rest": rest}}
        if fallback and step is None:
            restored, meta = ck.restore_newest_intact(templates, announce=lambda line: print(line, file=sys.stderr))
        else:
            restored, meta = ck.restore(templates, step=step)
    model = nnx.merge(graphdef, restored["model"]["params"], restored["model"]["rest"])
    model.eval()
    return model, config, run, int(meta["step"])


def _overrides(config: Any, base: str, model_name: str = "darswin-unet") -> dict:
    base_cfg = _entry(model_name).config(base)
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
    model_name: str = "darswin-unet",
) -> pathlib.Path:
    """Write `model` (a `model_name` of MODELS, with config `base` plus overrides) as a training-run workdir:
    <workdir>/run.json and <workdir>/checkpoints/<step> (orbax item "model" = {"params": nnx.Param state, "rest":
    everything else}), the layout `load_run` restores."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    overrides = _overrides(model.config, base, model_name)
    run = RunConfig(xi_range=(0.0, 1.0), model=model_name, config=base, overrides=overrides)
    (workdir / "run.json").write_text(json.dumps(run.to_json(), indent=2) + "\n")
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(workdir)) as ck:
        ck.save(step, {"model": {"params": params, "rest": rest}}, {"step": step, **(meta or {})})
    return workdir


def load_model(workdir: str | pathlib.Path, *, step: int | None = None) -> DarSwinUnet:
    """The model of a workdir written by `save_model` or by training, in eval mode."""
    return load_run(workdir, step=step)[0]


# Config fields that do not change what the encoder computes (decoder, head, task and speed options; DarSwin-Unet's
# and the baselines'): a pre-trained encoder fits a depth model whose config differs from its own only in these.
ENCODER_IRRELEVANT = frozenset(
    {
        "num_classes", "head_kernel", "unproject", "max_depth", "head_bn_eps",
        "head_bn_init_scale", "head_bn_momentum", "fused_expansion", "fused_tile", "remat", "hand_vjp",
        "drop_path_rate", "uper_channels", "pool_scales",
    }
)  # fmt: skip
# Config fields a depth run may change from the depth run it starts from: training and speed options only.
FINE_TUNE_IRRELEVANT = frozenset(
    {"fused_expansion", "fused_tile", "remat", "hand_vjp", "drop_path_rate", "head_bn_momentum"}
)  # fmt: skip


def _shapes(state: Any) -> list[tuple[str, tuple[int, ...]]]:
    flat = jax.tree_util.tree_flatten_with_path(state)[0]
    return [(jax.tree_util.keystr(path), tuple(np.shape(v))) for path, v in flat]


def _load(target: nnx.Module, source: nnx.Module, what: str, workdir: Any) -> int:
    """Copy `source`'s parameters and batch statistics into `target` (the same tree, checked); → values copied.
    Copies: a buffer shared by two parameters could not be donated to the train step."""
    weights = nnx.Any(nnx.Param, nnx.BatchStat)
    state = jax.tree.map(jnp.copy, nnx.state(source, weights))
    if _shapes(state) != _shapes(nnx.state(target, weights)):  # equal configs give equal trees
        raise ValueError(f"--init-from {workdir}: its {what}'s parameter tree does not match this model's")
    nnx.update(target, state)
    return sum(int(np.size(v)) for v in jax.tree.leaves(state))


def check_init_run(name: str, workdir: str | os.PathLike) -> RunConfig:
    """The run config of `workdir` when a depth model `name` can start from it (reading run.json only: train.py
    checks before it opens any data): a pre-training run whose encoder is of the kind `name` has, or a depth run of
    `name` itself; else ValueError."""
    run = load_run_config(resolve_workdir(workdir))
    if model_task(run.model) == "depth":
        if run.model != name:
            raise ValueError(
                f"--init-from {workdir}: that depth run trained {run.model!r}; a depth run starts only a run of the "
                f"same model ({name!r} here), a pre-training run (pretrain.py) any model of its encoder"
            )
        return run
    mine, theirs = _entry(name), MODELS[run.model]
    if mine.encoder != theirs.encoder:
        raise ValueError(
            f"--init-from {workdir}: it pre-trained a {theirs.encoder} encoder ({run.model}), but {name} has a "
            f"{mine.encoder} encoder (pre-train one with pretrain.py --model {mine.pretraining})"
        )
    return run


def _require_equal(mine: dict, theirs: dict, ignore: frozenset, what: str, advice: str) -> None:
    """ValueError naming every config field outside `ignore` where `theirs` (a trained run's) differs from `mine`."""
    differ = sorted(k for k in mine if k not in ignore and mine[k] != theirs.get(k))
    if differ:
        detail = ", ".join(f"{k}: {theirs.get(k)!r} there, {mine[k]!r} here" for k in differ)
        raise ValueError(f"{what} differs from this model's ({detail}); pass the same --config/--set {advice}")


def init_from_pretrained(
    model: nnx.Module, name: str, workdir: str | pathlib.Path, *, mirror_decoder: bool = True
) -> str:
    """Load a pre-training run's encoder (its latest checkpoint) into the depth `model` (registry `name`), in place.

    What loads: the encoder (and its batch statistics); the bottleneck LayerNorm for DarSwin-Unet and Swin-Unet;
    with `mirror_decoder`, each of their decoder Swin stages from the encoder stage of its geometry (as Swin-Unet
    initialises its decoder). UPerNet's decoder and the CNN's expanding path start fresh. ValueError when the run is
    not a pre-training run, its encoder is of another kind or its encoder config differs. → a one-line summary.

    From a depth run of the same model (fine-tuning), every parameter and batch statistic loads; its config must
    equal this model's but for training and speed options (`FINE_TUNE_IRRELEVANT`)."""
    source = check_init_run(name, workdir)
    trained, config, _, step = load_run(workdir)
    mine, theirs = dataclasses.asdict(model.config), dataclasses.asdict(config)
    if model_task(source.model) == "depth":
        _require_equal(mine, theirs, FINE_TUNE_IRRELEVANT, f"--init-from {workdir}: its model config", "as that run")
        loaded = _load(model, trained, "model", workdir)
        return f"initialised from depth run {workdir} (step {step}): the whole model, {loaded:,} values"
    _require_equal(mine, theirs, ENCODER_IRRELEVANT, f"--init-from {workdir}: its encoder config", "for the encoder")
    field = encoder_field(name)
    loaded = _load(getattr(model, field), getattr(trained, field), "encoder", workdir)
    if isinstance(model, (DarSwinUnet, SwinUnet)):
        loaded += _load(model.norm, trained.norm, "bottleneck norm", workdir)
    mirrored = 0
    if mirror_decoder and isinstance(model, (DarSwinUnet, SwinUnet)):
        n = model.config.num_stages
        for j in range(1, n):  # decoder stage j works at the geometry of encoder stage n − 1 − j
            mirrored += _load(model.decoder_stages[j - 1], trained.encoder.stages[n - 1 - j], "stage", workdir)
    with_norm = " and bottleneck norm" if isinstance(model, (DarSwinUnet, SwinUnet)) else ""
    return f"initialised from pre-training run {workdir} (step {step}): encoder{with_norm} {loaded:,} values" + (
        f", decoder Swin stages {mirrored:,} mirrored from the encoder" if mirrored else ""
    )
