"""The encoder pre-training a depth run starts from: its recipe, and the cache that `train.py` fills on its own.

`pretrain.py` runs a pre-training where you ask (docs/training.md#pre-training). `train.py`'s default for
DarSwin-Unet's CPU configs (`--init-from auto`; a baseline's on request) runs the built-in one itself before the
depth training, once: the finished run is kept under $DARSWIN_CACHE/pretrain/ (see `data.common.cache_dir`), named
by everything that defines it, and reused by every later depth run of the same encoder, band and seed; an
interrupted one resumes.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Any

from darswin_jax._lock import file_lock
from darswin_jax.rundir import RunConfig, train_state
from darswin_jax.train.recipes import PRETRAIN

__all__ = ["auto_pretraining_applies", "builtin_pretraining", "cached_pretraining", "encoder_overrides"]


def encoder_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """The model-config fields of a depth run that its encoder depends on (a pre-training must share them)."""
    from darswin_jax.models.io import ENCODER_IRRELEVANT

    return {k: v for k, v in overrides.items() if k not in ENCODER_IRRELEVANT}


def builtin_pretraining(
    *,
    model: str = "darswin-unet",
    xi_range: tuple[float, float],
    band: str | None,
    config: str,
    overrides: dict[str, Any],
    steps: int,
    seed: int,
    render_size: int = 512,
    style: str = "classic",
) -> RunConfig:
    """The RunConfig of `pretrain.py --model CLASSIFIER --xi-band/--xi-range ... --steps STEPS --seed SEED` on the
    built-in scenes with its other defaults, for a depth run's `model` (CLASSIFIER: the one that pre-trains its
    encoder), `config` and `overrides` (their encoder fields), on built-in scenes of `style`."""
    from darswin_jax.models.io import MODELS

    d = PRETRAIN
    return RunConfig(
        xi_range=(float(xi_range[0]), float(xi_range[1])),
        band=band,
        model=MODELS[model].pretraining,
        config=config,
        overrides={**encoder_overrides(overrides), "num_classes": d.classes},
        steps=steps,
        batch_size=d.batch_size,
        seed=seed,
        base_lr=d.lr,
        optimizer=d.optimizer,
        warmup_steps=min(d.warmup_steps, steps // 10),
        val_images=d.val_images,
        data_options={"count": d.panoramas, "num_classes": d.classes, "style": style},
        loader_options={"augment": d.augment, "render_size": render_size},
    )


def auto_pretraining_applies(run: RunConfig) -> str | None:
    """None when `--init-from auto` pre-trains for this depth run, else why not (one line, for the log).

    It applies to the CPU configs of every depth model on the built-in data and a ξ range (the default only for
    darswin-unet, where it was measured to help); the published sizes keep their published recipe."""
    from darswin_jax.models.io import MODELS

    if MODELS[run.model].pretraining is None:
        return f"{run.model} is not a depth model with an encoder to pre-train"
    if run.config == "paper":
        return "--config paper keeps the published recipe (its encoder: --init-from RUN)"
    if run.xi_range is None:
        return "a lens-family run (pre-train on a ξ band with pretrain.py and pass --init-from RUN)"
    if run.data is not None:
        return "--data: the built-in pre-training is measured on the built-in scenes only (pretrain.py --data)"
    return None


def _cache_root() -> pathlib.Path:
    from darswin_jax.data.common import cache_dir

    return cache_dir() / "pretrain"


def cache_path(pre: RunConfig, *, legacy: bool = False) -> pathlib.Path:
    """$DARSWIN_CACHE/pretrain/[<classifier>-]<config>-<band>-<steps>steps-seed<seed>-<hash of the whole RunConfig>
    (no classifier name for DarSwin's, whose folders were named before the baselines had one). legacy: the folder
    of a classic-scenes pre-training cached before the scene styles existed (its hash without the style)."""
    config = pre.to_json()
    if legacy:
        config["data_options"] = {k: v for k, v in config["data_options"].items() if k != "style"}
    text = json.dumps(config, sort_keys=True)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    tag = pre.band or f"xi{pre.xi_range[0]:g}-{pre.xi_range[1]:g}"
    prefix = "" if pre.model == "darswin-classifier" else f"{pre.model}-"
    return _cache_root() / f"{prefix}{pre.config}-{tag}-{pre.steps}steps-seed{pre.seed}-{digest}"


def cached_pretraining(pre: RunConfig, *, progress: bool = True) -> tuple[pathlib.Path, dict[str, Any] | None]:
    """The finished pre-training run `pre` in the cache: reused when it is there, resumed when interrupted, else
    trained now. → (its folder, the training summary or None when it was reused as it was).

    The summary says whether the pre-training was interrupted (a signal): the caller then stops too."""
    from darswin_jax.train.loop import train

    workdir = cache_path(pre)
    if pre.data_options.get("style", "classic") == "classic" and train_state(workdir) != "done":
        legacy = cache_path(pre, legacy=True)  # the same pre-training, cached before the styles: kept, not redone
        if train_state(legacy) == "done":
            print(f"pre-trained encoder: {legacy} (cached)", flush=True)
            return legacy, None
    lock = workdir.with_name(workdir.name + ".lock")  # two depth runs started at once pre-train only once
    with file_lock(lock, waiting=f"waiting for another process's pre-training ({workdir})"):
        state = train_state(workdir)  # the folder's name hashes the whole config, its steps included
        if state == "done":
            print(f"pre-trained encoder: {workdir} (cached)", flush=True)
            return workdir, None
        print(
            f"pre-training the encoder first ({pre.steps} steps of {pre.model} on built-in scenes, ξ "
            f"[{pre.xi_range[0]:g}, {pre.xi_range[1]:g}]; kept for later runs in {workdir}; --init-from none skips "
            "it)",
            flush=True,
        )
        summary = train(pre, workdir, resume=state == "partial", progress=progress)
    return workdir, summary
