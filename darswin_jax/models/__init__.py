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
from darswin_jax.models.io import load_model, save_model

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
