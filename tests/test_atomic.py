"""The atomic-write helper (darswin_jax._atomic): the target is replaced whole or not at all, nothing is left over."""

import json
import os
import threading

import numpy as np
import pytest

from darswin_jax._atomic import atomic_path


def test_replaces_the_target_only_when_the_block_succeeds(tmp_path):
    target = tmp_path / "manifest.json"
    target.write_text("old")
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".manifest.json.") and not tmp.exists()
        tmp.write_text(json.dumps({"new": 1}))
        assert target.read_text() == "old"  # readers still see the complete old file
    assert json.loads(target.read_text()) == {"new": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


def test_a_failed_write_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "x.npy"
    np.save(target, np.arange(3))
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half a fi")
            raise RuntimeError("disk full")
    np.testing.assert_array_equal(np.load(target), np.arange(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]
    with pytest.raises(FileNotFoundError):  # a block that writes nothing is an error, and creates nothing
        with atomic_path(tmp_path / "never.json"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]


def test_numpy_writers_that_append_a_suffix_write_the_temporary_itself(tmp_path):
    arrays = {"image": np.ones((2, 3), np.float32), "xi": np.float32(0.5)}
    with atomic_path(tmp_path / "set.npz") as tmp:
        np.savez(tmp, **arrays)
    with atomic_path(tmp_path / "rgb.npy") as tmp:
        np.save(tmp, arrays["image"])
    with np.load(tmp_path / "set.npz") as z:
        assert sorted(z.files) == ["image", "xi"] and float(z["xi"]) == 0.5
    np.testing.assert_array_equal(np.load(tmp_path / "rgb.npy"), arrays["image"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rgb.npy", "set.npz"]


def test_a_symlink_replaced_atomically(tmp_path):
    for name in ("run-a", "run-b"):
        (tmp_path / name).mkdir()
        with atomic_path(tmp_path / "latest") as tmp:
            tmp.symlink_to(name)
        assert os.readlink(tmp_path / "latest") == name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "run-a", "run-b"]


def test_concurrent_writers_never_expose_a_partial_file(tmp_path):
    target = tmp_path / "cache.json"
    payloads = [json.dumps({"writer": i, "data": list(range(2000))}) for i in range(4)]
    errors = []

    def write(i):
        try:
            for _ in range(25):
                with atomic_path(target) as tmp:
                    tmp.write_text(payloads[i])
        except Exception as err:  # noqa: BLE001
            errors.append(err)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    seen = set()
    while any(t.is_alive() for t in threads):
        if target.exists():
            seen.add(target.read_text())
    for t in threads:
        t.join()
    assert not errors
    assert seen <= set(payloads) and target.read_text() in payloads
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.json"]
