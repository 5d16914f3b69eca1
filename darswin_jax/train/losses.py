"""The training loss of DarSwin-Unet: the scale-invariant log loss (docs/reference.md#training)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from darswin_jax.metrics import SILOG_LAMBDA, check_depth_shapes, valid_pixels

__all__ = ["SILOG_LAMBDA", "silog_loss"]

# The published loss replaces a zero prediction by this before the log, so ln(0) never appears.
_MIN_PRED = 1e-24


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with value 0 and gradient 0 at x <= 0 (plain sqrt has an infinite gradient at 0, hence NaN)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def silog_loss(pred: jax.Array, target: jax.Array, mask: jax.Array, *, lam: float = SILOG_LAMBDA) -> jax.Array:
    """Scale-invariant log loss, pooled over the valid pixels of the whole batch.

    pred, target: (B, H, W) or (B, H, W, 1) depth in metres; mask: the same shape, bool (the loader's validity).
    Valid pixels V = mask & (target > 0); d = ln(target) − ln(pred) on V;
    loss = sqrt(mean_V d² − lam · (mean_V d)²), a float32 scalar.
    A batch with no valid pixel gives loss 0 and gradient 0 (never NaN).
    """
    pred, target, mask = check_depth_shapes(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask))
    valid = valid_pixels(target, mask)
    weight = valid.astype(jnp.float32)
    # Outside V the arguments of the logs are replaced by 1 so that neither value nor gradient can be NaN there.
    log_target = jnp.log(jnp.where(valid, target, 1.0))
    log_pred = jnp.log(jnp.where(valid, jnp.maximum(pred, _MIN_PRED), 1.0))
    d = (log_target - log_pred) * weight
    count = jnp.sum(weight)
    denom = jnp.maximum(count, 1.0)
    mean_d = jnp.sum(d) / denom
    mean_d2 = jnp.sum(d * d) / denom
    return _safe_sqrt(mean_d2 - lam * mean_d * mean_d).astype(jnp.float32)
