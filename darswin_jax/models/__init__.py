"""The DarSwin-Unet network (docs/reference.md#network), its classification variant, configurations, weight
conversion; the Cartesian baselines (docs/model.md#baselines)."""

from darswin_jax.models.baseline_config import CnnUnetConfig, SwinBaselineConfig, baseline_config
from darswin_jax.models.baselines import CnnClassifier, CnnUnet, SwinClassifier, SwinUnet, UperNet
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
    "CnnClassifier",
    "CnnUnet",
    "CnnUnetConfig",
    "DarSwinClassifier",
    "DarSwinEncoder",
    "DarSwinUnet",
    "FinalExpansion",
    "ModelConfig",
    "StageGeometry",
    "SwinBaselineConfig",
    "SwinClassifier",
    "SwinUnet",
    "UperNet",
    "baseline_config",
    "count_params",
    "get_config",
    "load_model",
    "save_model",
    "stage_geometry",
    "unproject",
]
