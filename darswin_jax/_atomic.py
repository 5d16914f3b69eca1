"""Atomic file replacement: write to a temporary name beside the target, then rename it over the target.

Readers, and other processes writing the same file (e.g. two runs filling one cache), only ever see the old file
or a complete new one: `os.replace` within one directory is atomic on POSIX and Windows.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh temporary path beside `path` for the caller to create (a file, a symlink); when the block
    ends without an exception it replaces `path`, otherwise it is removed.

    The temporary name is hidden (leading dot), unique to this process and call, and keeps `path`'s suffix, so
    writers that append one (``np.save``, ``np.savez``) write exactly there.

        with atomic_path(cache / "x.npz") as tmp:
            np.savez(tmp, **arrays)
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
