"""Training, evaluation and prediction for DarSwin-Unet: losses, metrics, optimiser, checkpoints, loops."""

from darswin_jax.metrics import (
    MEDIAN_METRIC_NAMES,
    METRIC_NAMES,
    depth_metrics,
    evaluation_metrics,
    mean_metrics,
    median_scale,
)
from darswin_jax.train.losses import SILOG_LAMBDA, silog_loss
from darswin_jax.train.optim import make_optimizer, poly_schedule

__all__ = [
    "MEDIAN_METRIC_NAMES",
    "METRIC_NAMES",
    "SILOG_LAMBDA",
    "depth_metrics",
    "evaluation_metrics",
    "make_optimizer",
    "mean_metrics",
    "median_scale",
    "poly_schedule",
    "silog_loss",
]
