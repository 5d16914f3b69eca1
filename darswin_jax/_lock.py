"""An exclusive lock between processes on one machine, held by a lock file (POSIX `flock`).

The kernel drops the lock when its holder exits, killed or not, so a stale lock file never blocks anyone. Where
`fcntl` is missing (Windows) every lock is granted at once: two processes then may do the same work twice.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

__all__ = ["file_lock", "lock_holder"]


@contextlib.contextmanager
def file_lock(
    path: str | os.PathLike, *, blocking: bool = True, waiting: str | None = None, record_pid: bool = False
) -> Iterator[bool]:
    """Hold an exclusive lock on the file `path` (created with its folder) for the block; yields whether it is held.

    blocking: wait until the lock is free, first printing `waiting` (if given) to stderr when another process
    holds it; else yield False at once when it is taken. record_pid: once held, the file holds this process's id
    (`lock_holder` reads it), for a refused process to name its holder."""
    try:
        import fcntl
    except ImportError:
        yield True
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not blocking:
                yield False
                return
            if waiting:
                print(waiting, file=sys.stderr, flush=True)
            fcntl.flock(f, fcntl.LOCK_EX)
        if record_pid:
            f.truncate(0)
            f.write(f"{os.getpid()}\n")
            f.flush()
        try:
            yield True
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def lock_holder(path: str | os.PathLike) -> int | None:
    """The process id a `file_lock(..., record_pid=True)` wrote into `path`, or None (no file, or not written yet)."""
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
