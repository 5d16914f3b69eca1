"""Hand freed heap memory back to the operating system after XLA compiles a large program.

glibc keeps freed heap in the process, so a large compilation's working set would stay on top of the next one
(figures: docs/performance.md#memory-release). Elsewhere (non-glibc platforms) the trim is a no-op. Process-wide:
`Predictor` / `Trainer` call it only with `release_memory`.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_unused_memory"]


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def release_unused_memory(*, clear_jax_caches: bool = False) -> bool:
    """Return free heap pages to the OS (glibc `malloc_trim(0)`); True when memory was released.

    clear_jax_caches=True first drops JAX's compiled-function caches (`jax.clear_caches()`), e.g. the small
    programs of an eager initialisation. Everything compiled so far recompiles on its next call, so do it once,
    before compiling the training step.
    """
    if clear_jax_caches:
        import gc

        import jax

        jax.clear_caches()
        gc.collect()
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False
