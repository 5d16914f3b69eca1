"""The optimiser of the published trainer: SGD with momentum, coupled weight decay and a poly schedule (SPEC §7)."""

from __future__ import annotations

import optax

__all__ = ["make_optimizer", "poly_schedule"]


def poly_schedule(max_steps: int, *, base_lr: float = 0.01, power: float = 0.9) -> optax.Schedule:
    """lr(t) = base_lr · (1 − (t − 1)/max_steps)^power for t ≥ 1 and lr(0) = base_lr.

    The published trainer steps with the current lr and only then sets lr = base_lr · (1 − it/max_it)^power,
    so steps 0 and 1 both run at base_lr (shared/golden sgd_poly.npz): ``transition_begin=1`` reproduces that.
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    return optax.polynomial_schedule(
        init_value=base_lr, end_value=0.0, power=power, transition_steps=max_steps, transition_begin=1
    )


def make_optimizer(
    max_steps: int,
    *,
    base_lr: float = 0.01,
    momentum: float = 0.9,
    weight_decay: float = 1e-4,
    power: float = 0.9,
) -> optax.GradientTransformation:
    """PyTorch-equivalent SGD: d = g + weight_decay · w (before momentum); buf = momentum · buf + d; w -= lr · buf.

    Weight decay applies to every parameter it is given (the published trainer decays all of them); BatchNorm
    statistics are not parameters and must not be passed in. The schedule is `poly_schedule`.
    """
    schedule = poly_schedule(max_steps, base_lr=base_lr, power=power)
    return optax.chain(
        optax.add_decayed_weights(weight_decay),
        optax.sgd(schedule, momentum=momentum),
    )
