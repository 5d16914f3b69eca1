"""Whether a folder that a command will write (perhaps not made yet) can be written, checked before the work starts.

The check writes a nameless temporary file in the folder, or in its nearest existing ancestor when the folder is not
there yet, and lets the kernel answer: permission bits, a read-only mount or an immutable folder (which stop root
too, unlike the bits `os.access` reads) all refuse it the same way. Nothing is left behind and nothing is created.
"""

from __future__ import annotations

import os
import pathlib
import tempfile

__all__ = ["check_writable"]


def check_writable(path: str | os.PathLike, what: str) -> None:
    """ValueError naming `what` (e.g. "--workdir") and `path` unless the folder `path` can be made and written."""
    path = pathlib.Path(os.path.abspath(path))
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{what} {path}: {probe} is a file, not a folder; choose another folder")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as err:
        where = "cannot write in it" if probe == path else f"cannot create it in {probe}"
        raise ValueError(f"{what} {path}: {where} ({err.strerror}); choose a folder you can write to") from None
