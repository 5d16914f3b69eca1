"""Per-backend defaults: which of the package's equivalent formulations each JAX platform runs, in `DEFAULTS`.

Every entry picks between formulations of one computation that agree to float rounding and differ in speed or
memory only:
- `hand_vjp`, `remat`, `fused_expansion`, `fused_tile`: what a `ModelConfig` field left at None (its default) means
  (docs/model.md, "Configurations"); a value set in the config wins on every platform;
- `native_polar_gather`: whether `sampling.sample_polar(impl="auto")` may run the compiled kernel of
  `darswin_jax.native` where DARSWIN_NATIVE=1 asks for it (the kernel exists for XLA:CPU only).

The CPU entry rests on XLA:CPU measurements (docs/performance.md). The GPU entry is to be set from the figures of
`benchmarks/gpu_check.py` run on a GPU (docs/performance.md#gpu-check); a platform without an entry (a TPU) takes
the GPU's.

A choice is read when a function is traced, for `platform()`: the platform named by the innermost `use(...)` (the
`Trainer` and `Predictor` name their mesh's), else that of `jax.default_device`, else `jax.default_backend()`.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from typing import Any

import jax

__all__ = ["DEFAULTS", "MODEL_FIELDS", "choice", "mesh_platform", "normalise", "platform", "remat_stage", "use"]

# The ModelConfig fields whose None takes the platform's choice.
MODEL_FIELDS = ("hand_vjp", "remat", "fused_expansion", "fused_tile")

DEFAULTS: dict[str, dict[str, Any]] = {
    # XLA:CPU, measured: docs/performance.md and docs/model.md "Speed and memory".
    "cpu": {"hand_vjp": True, "remat": (0,), "fused_expansion": True, "fused_tile": 2048, "native_polar_gather": True},
    # Not measured on a GPU: the CPU's choices (a GPU runs what the CPU runs), without the CPU-only kernel. Set
    # these from benchmarks/gpu_check.py's output (docs/performance.md#gpu-check).
    "gpu": {"hand_vjp": True, "remat": (0,), "fused_expansion": True, "fused_tile": 2048, "native_polar_gather": False},
}

_state = threading.local()


def normalise(name: str) -> str:
    """A JAX platform or lowering-platform name → the key of `DEFAULTS` it falls under ("cuda", "rocm" → "gpu")."""
    name = str(name).lower()
    return "gpu" if name in ("cuda", "rocm") else name


def platform() -> str:
    """The platform a function traced now is for: `use(...)`'s, else `jax.default_device`'s, else the default
    backend's (normalised)."""
    named = getattr(_state, "platform", None)
    if named is not None:
        return named
    device = jax.config.jax_default_device
    if device is None:
        return normalise(jax.default_backend())
    return normalise(device if isinstance(device, str) else device.platform)


@contextlib.contextmanager
def use(name: str | None) -> Iterator[None]:
    """Trace for platform `name` (None: no change): the choices read inside are that platform's."""
    previous = getattr(_state, "platform", None)
    _state.platform = previous if name is None else normalise(name)
    try:
        yield
    finally:
        _state.platform = previous


def mesh_platform(mesh: jax.sharding.Mesh) -> str:
    """The platform of a mesh's devices (normalised); ValueError when they mix platforms."""
    names = {normalise(d.platform) for d in mesh.devices.flat}
    if len(names) != 1:
        raise ValueError(f"a mesh's devices must share one platform, got {sorted(names)}")
    return names.pop()


def choice(name: str, platform_name: str | None = None) -> Any:
    """`DEFAULTS`' value of `name` for `platform_name` (default: `platform()`); a platform without an entry takes
    the GPU's."""
    key = normalise(platform_name) if platform_name is not None else platform()
    entry = DEFAULTS.get(key, DEFAULTS["gpu"])
    if name not in entry:
        raise KeyError(f"darswin_jax.backend.DEFAULTS[{key!r}] has no {name!r}; its keys: {sorted(entry)}")
    value = entry[name]
    if name == "native_polar_gather" and value and key != "cpu":
        raise ValueError(f"DEFAULTS[{key!r}]['native_polar_gather'] must be False: the kernel is XLA:CPU only")
    return value


def remat_stage(remat: bool | tuple[int, ...] | None, stage: int) -> bool:
    """Whether encoder stage `stage` (and its mirrored decoder stage) recomputes its activations under a
    `ModelConfig.remat` value (None: the platform's choice)."""
    remat = choice("remat") if remat is None else remat
    return remat if isinstance(remat, bool) else stage in remat
