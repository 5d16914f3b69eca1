"""The optional compiled CPU kernel of `sampling.sample_polar` (polar grid + bilinear gather), opt-in.

`sample_polar` uses the pure-XLA gather unless asked for the kernel: ``impl="native"``, or ``DARSWIN_NATIVE=1`` in the
environment for ``impl="auto"``. Nothing here is built or loaded before one of those asks (or a direct call of
`status`, `available`, `require` or `build`). Both give the same values (to float rounding) and the same derivatives.
The kernel is C++ (``darswin_jax/csrc/polar_bilinear.cc``) for XLA's FFI, compiled once per machine with the host's
C++ compiler (``$CXX``, else ``c++``/``g++``/``clang++``) at ``-O3 -march=native`` into ``$DARSWIN_CACHE/native``
(default ``~/.cache/darswin_jax/native``), the file named by a hash of the source, the jaxlib version and the CPU.
It is used only where it compiles with AVX-512 or AVX2 (its portable C++ path is slower than the XLA gather). Why
it exists: XLA:CPU fetches every gathered value with a scalar load and a vector insert, the kernel with hardware
gathers (figures, and the one CPU they were measured on, in docs/performance.md#compiled-cpu-kernel; where gathers
are slow, compare the two with ``benchmarks/bench_geometry.py`` before opting in).

Control: ``DARSWIN_NATIVE`` unset, ``0`` or ``off`` (the default): ``impl="auto"`` is the XLA gather and never
touches the kernel; ``1`` or ``on``: ``impl="auto"`` uses the kernel on a single-CPU-device process and raises if it
cannot be built. `status()` says what happened once it has been asked.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

from darswin_jax._atomic import atomic_path

__all__ = [
    "SOURCE",
    "TARGET",
    "Status",
    "available",
    "build",
    "load",
    "polar_bilinear",
    "register",
    "require",
    "requested",
    "status",
]

SOURCE = Path(__file__).with_name("csrc") / "polar_bilinear.cc"
TARGET = "darswin_polar_bilinear"
_FAST_ISAS = ("avx512", "avx2")


@dataclass(frozen=True)
class Status:
    """Whether the kernel is in use: `ok`; `isa` it was compiled for; `library` path; `reason` when it is not."""

    ok: bool
    isa: str = ""
    library: str = ""
    reason: str = ""


_lock = threading.Lock()
_status: Status | None = None


def requested() -> bool:
    """Whether ``DARSWIN_NATIVE`` asks ``sample_polar(impl="auto")`` for the kernel (read at each call)."""
    value = os.environ.get("DARSWIN_NATIVE", "").strip().lower()
    if value in ("", "0", "off", "false", "no"):
        return False
    if value in ("1", "on", "true", "yes"):
        return True
    raise ValueError(f"DARSWIN_NATIVE must be 0 or 1, got {value!r}")


def _cache_dir() -> Path:
    root = os.environ.get("DARSWIN_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "darswin_jax") / "native"


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        path = shutil.which(name) if name else None
        if path:
            return path
    return None


def _cpu_signature() -> str:
    """The CPU the library is compiled for (-march=native): its model and feature flags where Linux tells them."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        lines = [line for line in info.splitlines() if line.startswith(("model name", "flags", "Features"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor() or platform.machine()


def build(
    *,
    compiler: str | None = None,
    flags: tuple[str, ...] = ("-march=native",),
    out_dir: Path | None = None,
    quiet: bool = False,
) -> Path:
    """Compile the kernel (cached) and return the library's path. Raises RuntimeError with the compiler's output.

    A compilation (a few seconds, once per machine) says so on stderr unless `quiet`.

    `flags` are added to ``-O3 -std=c++17 -shared -fPIC``; tests use e.g. ``("-march=native", "-mno-avx512f")`` to
    build the AVX2 variant on an AVX-512 machine.
    """
    compiler = compiler or _compiler()
    if compiler is None:
        raise RuntimeError("no C++ compiler found (set $CXX, or install g++ or clang++)")
    if shutil.which(compiler) is None:
        raise RuntimeError(f"C++ compiler {compiler!r} not found")
    include = jax.ffi.include_dir()
    command = [compiler, "-O3", "-std=c++17", "-shared", "-fPIC", *flags, f"-I{include}", str(SOURCE)]
    key = hashlib.sha256()
    parts = (SOURCE.read_bytes(), " ".join(command), jaxlib.__version__, _cpu_signature())
    for part in parts:
        key.update(part if isinstance(part, bytes) else part.encode())
        key.update(b"\0")
    out_dir = Path(out_dir) if out_dir is not None else _cache_dir()
    library = out_dir / f"polar_bilinear-{key.hexdigest()[:16]}.so"
    if library.exists():
        return library
    out_dir.mkdir(parents=True, exist_ok=True)
    if not quiet:
        print(f"darswin_jax: compiling the CPU polar gather kernel once ({library})", file=sys.stderr, flush=True)
    # Compile to a private name and rename: a concurrent process never loads a half-written library.
    with atomic_path(library) as partial:
        result = subprocess.run([*command, "-o", str(partial)], capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise RuntimeError(f"compiling {SOURCE.name} failed ({' '.join(command)}):\n{result.stderr.strip()}")
    return library


def load(library: Path) -> tuple[ctypes.CDLL, str]:
    """Load a built library: (handle, the ISA it was compiled for)."""
    lib = ctypes.CDLL(str(library))
    lib.darswin_native_isa.restype = ctypes.c_char_p
    return lib, lib.darswin_native_isa().decode()


def register(lib: ctypes.CDLL, target: str = TARGET) -> None:
    """Register a loaded library's kernel with XLA:CPU under the FFI target name `target`."""
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(lib.DarswinPolarBilinear), platform="cpu")


def polar_bilinear(image, radii, cos, sin, *, centre: float, scale: float, target: str = TARGET) -> jax.Array:
    """The kernel: image (..., H, W, C), radii (..., R) → (..., R, A, C) float32 (A = len(cos) = len(sin)).

    Sample (i, k) of a batch element is the bilinear value at row = centre + (r_i cos_k) · scale,
    col = centre + (r_i sin_k) · scale (align-corners, zero outside). `cos` and `sin` are host arrays (they
    become attributes of the call). CPU only; vmaps (batch dimensions are broadcast). Not differentiable:
    `sampling.sample_polar` gives it the XLA gather's derivatives.
    """
    image = jnp.asarray(image, jnp.float32)
    radii = jnp.asarray(radii, jnp.float32)
    cos = np.ascontiguousarray(cos, np.float32)
    sin = np.ascontiguousarray(sin, np.float32)
    if image.ndim < 3 or radii.ndim != image.ndim - 2 or radii.shape[:-1] != image.shape[:-3]:
        raise ValueError(
            f"polar_bilinear: image (..., H, W, C) and radii (..., R) with the same batch dimensions expected, "
            f"got {image.shape} and {radii.shape}"
        )
    if cos.ndim != 1 or cos.shape != sin.shape:
        raise ValueError(f"polar_bilinear: cos and sin must be 1-D of one length, got {cos.shape} and {sin.shape}")
    out = jax.ShapeDtypeStruct((*radii.shape, cos.shape[0], image.shape[-1]), jnp.float32)
    call = jax.ffi.ffi_call(target, out, vmap_method="broadcast_all")
    return call(image, radii, cos=cos, sin=sin, centre=np.float32(centre), scale=np.float32(scale))


def _init() -> Status:
    try:
        library = build()
        lib, isa = load(library)
        if isa not in _FAST_ISAS:
            reason = f"compiled without AVX2/AVX-512 ({isa}): slower than the XLA gather"
            return Status(False, isa, str(library), reason)
        register(lib)
        return Status(True, isa, str(library))
    except Exception as error:  # noqa: BLE001 - any failure means: not available, and say why
        return Status(False, reason=str(error))


def status() -> Status:
    """Build and register the kernel on first call (thread-safe); later calls return the same answer. Never raises:
    a kernel that cannot be built or is not worth using is ``Status(ok=False, reason=...)``."""
    global _status
    if _status is None:
        with _lock:
            if _status is None:
                _status = _init()
    return _status


def available() -> bool:
    """True when `sample_polar` can use the compiled kernel on CPU (builds it on first call)."""
    return status().ok


def require() -> Status:
    """`status()`, raising RuntimeError when the kernel is not in use."""
    s = status()
    if not s.ok:
        raise RuntimeError(f"the native polar gather is not available: {s.reason}")
    return s
