"""The DarSwin-Unet network (docs/reference.md#network), its classification variant, configurations, weight
conversion."""

from darswin_jax.models.classifier import DarSwinClassifier
from darswin_jax.models.config import CONFIGS, ModelConfig, StageGeometry, get_config, stage_geometry
from darswin_jax.models.darswin_unet import (
    DarSwinEncoder,
    DarSwinUnet,
    FinalExpansion,
    count_params,
    unproject,
)


def save_model(model, workdir, **kwargs):
    """Write a model as a training-run workdir (run.json + orbax checkpoints/<step>); see `convert.save_model`."""
    from darswin_jax.models.convert import save_model as _save

    return _save(model, workdir, **kwargs)


def load_model(workdir, *, step=None):
    """The model of a workdir (written by `save_model` or by training), in eval mode."""
    from darswin_jax.models.convert import load_model as _load

    return _load(workdir, step=step)


__all__ = [
    "CONFIGS",
    "DarSwinClassifier",
    "DarSwinEncoder",
    "DarSwinUnet",
    "FinalExpansion",
    "ModelConfig",
    "StageGeometry",
    "count_params",
    "get_config",
    "load_model",
    "save_model",
    "stage_geometry",
    "unproject",
]
