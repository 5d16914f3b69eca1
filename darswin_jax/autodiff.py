"""One switch between the package's hand-written backward rules and plain JAX autodiff of the same forward.

The models' fused ops (all in `models.ops`, with what each saves; the k-NN mean in `knn`) carry
`jax.custom_vjp` rules written for XLA:CPU's speed and memory; each computes exactly what its forward
expression computes. Under `plain_autodiff()` (or with the environment variable DARSWIN_PLAIN_AUTODIFF=1) every
such op calls its plain forward instead, so JAX differentiates that: a second implementation of every gradient
to check the rules against, and a fallback where the rules are not the fast choice (e.g. on a GPU).

The choice is made when a function is traced: a function jitted under one setting keeps it.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections.abc import Callable, Iterator

__all__ = ["for_config", "hand_vjp", "plain_autodiff", "use_plain_autodiff"]

ENV_VAR = "DARSWIN_PLAIN_AUTODIFF"
_state = threading.local()


def use_plain_autodiff() -> bool:
    """Whether ops traced now use plain autodiff: the innermost `plain_autodiff` context, else the variable."""
    value = getattr(_state, "plain", None)
    if value is not None:
        return value
    env = os.environ.get(ENV_VAR, "0").strip().lower()
    if env not in ("", "0", "1", "false", "true"):
        raise ValueError(f"{ENV_VAR} must be 0 or 1, got {os.environ[ENV_VAR]!r}")
    return env in ("1", "true")


@contextlib.contextmanager
def plain_autodiff(enabled: bool = True) -> Iterator[None]:
    """Trace the package's ops with plain autodiff (enabled=True) or with their hand-written rules (False)."""
    previous = getattr(_state, "plain", None)
    _state.plain = bool(enabled)
    try:
        yield
    finally:
        _state.plain = previous


def for_config(hand_vjp: bool) -> contextlib.AbstractContextManager:
    """The context a model enters for its config's `hand_vjp` field: plain autodiff when False, else nothing
    (so that DARSWIN_PLAIN_AUTODIFF=1 still applies to a model configured with the rules)."""
    return contextlib.nullcontext() if hand_vjp else plain_autodiff()


def hand_vjp(rule) -> Callable:
    """Wrap a `jax.custom_vjp` function: its rule normally, its undecorated forward under plain autodiff."""

    @functools.wraps(rule.fun)
    def call(*args):
        return rule.fun(*args) if use_plain_autodiff() else rule(*args)

    call.rule = rule
    return call
