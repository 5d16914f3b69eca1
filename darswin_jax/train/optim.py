"""Optimisers: the published trainer's SGD (momentum, coupled weight decay, poly schedule;
docs/reference.md#training; the `paper` recipe's) and AdamW (the default recipe's, a deviation, see
docs/training.md), both with an optional linear warm-up."""

from __future__ import annotations

import optax

__all__ = ["OPTIMIZERS", "make_optimizer", "make_schedule", "poly_schedule"]

OPTIMIZERS = ("sgd", "adamw")


def poly_schedule(max_steps: int, *, base_lr: float = 0.01, power: float = 0.9) -> optax.Schedule:
    """lr(t) = base_lr · (1 − (t − 1)/max_steps)^power for t ≥ 1 and lr(0) = base_lr.

    The published trainer steps with the current lr and only then sets lr = base_lr · (1 − it/max_it)^power,
    so steps 0 and 1 both run at base_lr (tests/golden/sgd_poly.npz): ``transition_begin=1`` reproduces that.
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return optax.polynomial_schedule(
        init_value=base_lr, end_value=0.0, power=power, transition_steps=max_steps, transition_begin=1
    )


def make_schedule(
    max_steps: int, *, base_lr: float = 0.01, power: float = 0.9, warmup_steps: int = 0
) -> optax.Schedule:
    """`poly_schedule`, or with warmup_steps > 0: lr rises linearly from base_lr / warmup_steps at step 0 to
    base_lr at step warmup_steps, then decays as poly over the remaining max_steps − warmup_steps steps."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if not 0 <= warmup_steps < max_steps:
        raise ValueError(f"warmup_steps must be in [0, max_steps = {max_steps}), got {warmup_steps}")
    if warmup_steps == 0:
        return poly_schedule(max_steps, base_lr=base_lr, power=power)
    warm = optax.linear_schedule(base_lr / warmup_steps, base_lr, warmup_steps - 1)
    decay = optax.polynomial_schedule(
        init_value=base_lr, end_value=0.0, power=power, transition_steps=max_steps - warmup_steps + 1
    )
    return optax.join_schedules([warm, decay], [warmup_steps - 1])


def make_optimizer(
    max_steps: int,
    *,
    base_lr: float = 0.01,
    momentum: float = 0.9,
    weight_decay: float = 1e-4,
    power: float = 0.9,
    optimizer: str = "sgd",
    warmup_steps: int = 0,
) -> optax.GradientTransformation:
    """The training optimiser over `make_schedule(max_steps, base_lr, power, warmup_steps)`.

    "sgd" (the published one, PyTorch-equivalent): d = g + weight_decay · w (before momentum);
    buf = momentum · buf + d; w -= lr · buf. "adamw": `optax.adamw` (b1 = 0.9, b2 = 0.999, eps = 1e-8) with
    decoupled weight decay w -= lr · weight_decay · w; `momentum` is ignored.
    Weight decay applies to every parameter it is given (the published trainer decays all of them); BatchNorm
    statistics are not parameters and must not be passed in.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {list(OPTIMIZERS)}")
    schedule = make_schedule(max_steps, base_lr=base_lr, power=power, warmup_steps=warmup_steps)
    if optimizer == "adamw":
        return optax.adamw(schedule, weight_decay=weight_decay)
    return optax.chain(
        optax.add_decayed_weights(weight_decay),
        optax.sgd(schedule, momentum=momentum),
    )
