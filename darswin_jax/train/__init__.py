"""Training, evaluation and prediction for DarSwin-Unet: losses, metrics, optimiser, checkpoints, loops."""

from darswin_jax.metrics import METRIC_NAMES, depth_metrics, mean_metrics
from darswin_jax.train.losses import SILOG_LAMBDA, silog_loss
from darswin_jax.train.optim import make_optimizer, poly_schedule

__all__ = [
    "METRIC_NAMES",
    "SILOG_LAMBDA",
    "depth_metrics",
    "make_optimizer",
    "mean_metrics",
    "poly_schedule",
    "silog_loss",
]
