"""Real panorama folders on small folders the tests write: both layouts, depth formats, the split manifest,
and every bad-input error (naming the file), or skipping with a warning and a count."""

import json

import cv2
import numpy as np
import OpenEXR
import pytest

from darswin_jax.data import Loader, open_source
from darswin_jax.data.folders import read_depth

H = 8


def _rgb(seed):
    return np.random.default_rng(seed).integers(0, 256, (H, 2 * H, 3), dtype=np.uint8)


def _depth(seed):
    return np.random.default_rng(seed + 100).uniform(0.5, 9.0, (H, 2 * H)).astype(np.float32)


def _write_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[..., ::-1])


def _write_exr(path, depth, channel="Z"):
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {channel: depth}) as f:
        f.write(str(path))


def _plain(root, n=8, kinds=("exr", "png", "npy")):
    for i in range(n):
        name = f"pano{i:02d}"
        _write_png(root / "rgb" / f"{name}.png", _rgb(i))
        kind = kinds[i % len(kinds)]
        d = _depth(i)
        if kind == "exr":
            _write_exr(root / "depth" / f"{name}.exr", d)
        elif kind == "png":
            (root / "depth").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "depth" / f"{name}.png"), np.round(d * 1000).astype(np.uint16))
        else:
            (root / "depth").mkdir(parents=True, exist_ok=True)
            np.save(root / "depth" / f"{name}.npy", d)
    return root


def test_plain_layout_all_depth_formats(tmp_path):
    src = open_source(_plain(tmp_path / "data"), cache=tmp_path / "cache", progress=False)
    assert src.layout == "plain" and len(src) == 8
    for i, name in enumerate(src.names):
        rgb, depth = src.load(i)
        k = int(name[-2:])
        np.testing.assert_array_equal(rgb, _rgb(k))
        tol = 5e-4 if k % 3 == 1 else 0  # 16-bit PNG holds millimetres
        np.testing.assert_allclose(depth, _depth(k), atol=tol + 1e-7)


def test_published_layout(tmp_path):
    root = tmp_path / "m3d"
    for i in range(4):
        scene = root / f"scene{i % 2}"
        _write_png(scene / f"{i}_spherical_1_emission_center_0.png", _rgb(i))
        _write_exr(scene / f"{i}_spherical_1_depth_center_0.exr", _depth(i), channel="Y")
    src = open_source(root, cache=tmp_path / "cache", progress=False)
    assert src.layout == "published"
    assert src.names[0] == "scene0/0_spherical_1_emission_center_0"
    np.testing.assert_allclose(src.load(0)[1], _depth(0))


def test_split_is_seeded_and_written_to_a_manifest(tmp_path):
    root = _plain(tmp_path / "data", n=20)
    a = open_source(root, cache=tmp_path / "c1", progress=False)
    b = open_source(root, cache=tmp_path / "c2", progress=False)
    c = open_source(root, cache=tmp_path / "c3", split_seed=1, progress=False)
    assert a.splits == b.splits and a.splits != c.splits
    assert len(a.splits["test"]) == 3 and len(a.splits["train"]) == 17  # 15 % of 20
    assert set(a.splits["test"]).isdisjoint(a.splits["train"])
    saved = json.loads(a.manifest.read_text())
    assert saved["test"] == a.splits["test"] and saved["split_seed"] == 0
    # an edited manifest is honoured (reproducible even when the listing changes)
    saved["test"], saved["train"] = saved["train"][:2], saved["train"][2:] + saved["test"]
    a.manifest.write_text(json.dumps(saved))
    d = open_source(root, cache=tmp_path / "c1", progress=False)
    assert d.splits["test"] == saved["test"]
    loader = Loader(d, batch_size=2, xi_range="low", size=8, render_size=8)
    assert next(loader)["image"].shape == (2, 8, 8, 3)
    loader.close()


def _break(root, how):
    if how == "missing depth":
        (root / "depth" / "pano00.exr").unlink()
        return "pano00.png", FileNotFoundError
    if how == "missing rgb":
        (root / "rgb" / "pano01.png").unlink()
        return "pano01.png|pano01", FileNotFoundError
    if how == "corrupt rgb":
        (root / "rgb" / "pano02.png").write_bytes(b"not a png")
        return "pano02.png", ValueError
    if how == "corrupt exr":
        (root / "depth" / "pano03.exr").write_bytes(b"not an exr")
        return "pano03.exr", ValueError
    if how == "wrong size":
        _write_png(root / "rgb" / "pano04.png", np.zeros((H, 2 * H + 2, 3), np.uint8))
        return "pano04", ValueError
    if how == "not 2:1":
        _write_png(root / "rgb" / "pano05.png", np.zeros((H, H, 3), np.uint8))
        np.save(root / "depth" / "pano05.npy", np.ones((H, H), np.float32))
        return "pano05.png", ValueError
    if how == "nan depth":
        d = _depth(6)
        d[2, 3] = np.nan
        _write_exr(root / "depth" / "pano06.exr", d)
        return "pano06.exr.*NaN", ValueError
    if how == "inf depth":
        d = _depth(7)
        d[0, 0] = np.inf
        (root / "depth" / "pano07.png").unlink()
        np.save(root / "depth" / "pano07.npy", d)
        return "pano07.npy.*inf", ValueError
    if how == "8-bit depth png":
        cv2.imwrite(str(root / "depth" / "pano01.png"), np.ones((H, 2 * H), np.uint8))
        return "pano01.png.*16-bit", ValueError
    raise AssertionError(how)


CASES = [
    "missing depth",
    "missing rgb",
    "corrupt rgb",
    "corrupt exr",
    "wrong size",
    "not 2:1",
    "nan depth",
    "inf depth",
    "8-bit depth png",
]


@pytest.mark.parametrize("how", CASES)
def test_bad_files_raise_naming_the_file(tmp_path, how):
    root = _plain(tmp_path / "data")
    match, kind = _break(root, how)
    with pytest.raises(kind, match=match):
        open_source(root, cache=tmp_path / "cache", progress=False)


@pytest.mark.parametrize("how", CASES)
def test_bad_files_can_be_skipped(tmp_path, how):
    root = _plain(tmp_path / "data")
    _break(root, how)
    with pytest.warns(UserWarning, match="skipped 1 of"):
        src = open_source(root, cache=tmp_path / "cache", on_error="skip", progress=False)
    assert len(src.skipped) == 1 and len(src) == 7


def test_inf_allowed_as_far(tmp_path):
    root = _plain(tmp_path / "data")
    _break(root, "inf depth")
    src = open_source(root, cache=tmp_path / "cache", allow_inf=True, progress=False)
    assert len(src) == 8
    assert np.isinf(read_depth(root / "depth" / "pano07.npy", allow_inf=True)).any()


def test_empty_or_unknown_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither the plain layout"):
        open_source(tmp_path / "empty", cache=tmp_path / "cache")
    with pytest.raises(FileNotFoundError, match="not found"):
        open_source(tmp_path / "nowhere", cache=tmp_path / "cache")
    with pytest.raises(ValueError, match="layout"):
        open_source(tmp_path / "empty", layout="matterport", cache=tmp_path / "cache")


def test_bad_file_found_at_load_time_is_named(tmp_path):
    root = _plain(tmp_path / "data")
    src = open_source(root, cache=tmp_path / "cache", progress=False)
    (root / "rgb" / "pano03.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="pano03.png"):
        src.load(src.names.index("pano03"))


def test_key_changes_when_a_file_changes(tmp_path):
    import os

    root = _plain(tmp_path / "data")
    a = open_source(root, cache=tmp_path / "cache", progress=False)
    b = open_source(root, cache=tmp_path / "cache", progress=False)
    assert a.key == b.key
    path = root / "depth" / "pano02.npy"
    np.save(path, _depth(2) * 0.5)
    os.utime(path, ns=(1, 10**18))
    c = open_source(root, cache=tmp_path / "cache", progress=False)
    assert c.key != a.key


def test_checked_pairs_are_not_decoded_again(tmp_path, monkeypatch):
    import os

    from darswin_jax.data import folders

    root = _plain(tmp_path / "data")
    open_source(root, cache=tmp_path / "cache", progress=False)
    calls = []
    real = folders.read_rgb
    monkeypatch.setattr(folders, "read_rgb", lambda p: calls.append(p) or real(p))
    open_source(root, cache=tmp_path / "cache", progress=False)
    assert calls == []
    # a file replaced since (new size / mtime) is checked again, and a bad one is still caught
    path = root / "rgb" / "pano04.png"
    path.write_bytes(b"broken")
    os.utime(path, ns=(1, 10**18))
    with pytest.raises(ValueError, match="pano04.png"):
        open_source(root, cache=tmp_path / "cache", progress=False)
    assert [p.name for p in calls] == ["pano04.png"]
