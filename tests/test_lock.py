"""`_lock.file_lock` between real processes: refused while another holds it, free once that process dies."""

import subprocess
import sys

import pytest

from darswin_jax._lock import file_lock

pytest.importorskip("fcntl")

HOLD = """
import sys, time
from darswin_jax._lock import file_lock
with file_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_lock_held_by_another_process_is_refused_then_freed_when_it_is_killed(tmp_path):
    path = tmp_path / "sub" / "pair.lock"  # its folder is created
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with file_lock(path, blocking=False) as held:
            assert held is False
    finally:
        holder.kill()  # no clean exit: the kernel drops its lock
        holder.wait()
    with file_lock(path, blocking=False) as held:
        assert held is True
        with file_lock(path, blocking=False) as again:  # a second open of the file, in this process, is refused too
            assert again is False
    with file_lock(path) as held:  # released at the end of the block
        assert held is True
