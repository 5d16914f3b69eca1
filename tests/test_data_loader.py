"""Loader: the batch contract, determinism for a seed, exact resume, ξ modes, finite epochs and error
hand-over.
"""

import json

import numpy as np
import pytest

from darswin_jax import lens
from darswin_jax.data import (
    RGB_MEAN,
    RGB_STD,
    XI_BANDS,
    Loader,
    ProceduralSource,
    fisheye_from_panorama,
    render_sample,
)

OPTS = dict(size=16, render_size=32)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return ProceduralSource(14, height=16, cache=tmp_path_factory.mktemp("cache"), progress=False)


def _take(loader, n):
    return [next(loader) for _ in range(n)]


def _equal(a, b):
    return all(np.array_equal(x[k], y[k]) for x, y in zip(a, b, strict=True) for k in x)


KB = "kb:-0.02..0.02,0.0..0.005,0.0,0.0"


def test_batch_contract(source):
    with Loader(source, batch_size=3, xi_range="medium", seed=0, **OPTS) as loader:
        b = next(loader)
    assert set(b) == {"image", "depth", "mask", "xi"}
    assert b["image"].shape == (3, 16, 16, 3) and b["image"].dtype == np.float32
    assert b["depth"].shape == (3, 16, 16) and b["depth"].dtype == np.float32
    assert b["mask"].dtype == np.bool_ and b["xi"].dtype == np.float32 and b["xi"].shape == (3,)
    lo, hi = XI_BANDS["medium"]
    assert np.all((b["xi"] >= lo) & (b["xi"] <= hi))
    assert np.all(b["depth"][~b["mask"]] == 0) and np.all(b["depth"][b["mask"]] > 0)
    rgb = b["image"] * RGB_STD + RGB_MEAN
    assert rgb.min() > -1e-5 and rgb.max() < 1 + 1e-5
    assert len(loader) == len(source.split_indices("train")) // 3


def test_deterministic_and_seed_dependent(source):
    a = _take(Loader(source, batch_size=4, xi_range=(0.0, 1.0), seed=5, **OPTS), 5)
    b = _take(Loader(source, batch_size=4, xi_range=(0.0, 1.0), seed=5, workers=1, prefetch=1, **OPTS), 5)
    c = _take(Loader(source, batch_size=4, xi_range=(0.0, 1.0), seed=6, **OPTS), 5)
    assert _equal(a, b)
    assert not np.array_equal(a[0]["xi"], c[0]["xi"])


def test_resume_is_exact(source):
    full = Loader(source, batch_size=4, xi_range="low", seed=1, **OPTS)
    first = _take(full, 4)  # crosses an epoch boundary (12 train panoramas, 3 batches per epoch)
    state = json.loads(json.dumps(full.get_state()))
    rest = _take(full, 4)
    full.close()
    resumed = Loader(source, batch_size=4, xi_range="low", seed=1, **OPTS)
    resumed.set_state(state)
    assert _equal(_take(resumed, 4), rest)
    # set_state on a running loader rewinds it
    resumed.set_state({"epoch": 0, "batch": 0, "seed": 1})
    assert _equal(_take(resumed, 4), first)
    resumed.close()
    assert state["epoch"] == 1 and state["batch"] == 1


def test_epoch_visits_every_train_panorama_once(source):
    loader = Loader(source, batch_size=1, xi_range="high", seed=3, **OPTS)
    order = loader.epoch_order(0)
    assert sorted(order.tolist()) == source.split_indices("train").tolist()
    assert not np.array_equal(order, loader.epoch_order(1))


def test_xi_per_panorama_is_fixed_across_epochs(source):
    loader = Loader(
        source,
        batch_size=12,
        xi_range=(0.0, 1.0),
        seed=2,
        xi_mode="panorama",
        augment="none",
        random_yaw=False,
        epochs=2,
        **OPTS,
    )
    e0, e1 = list(loader)
    by_pano0 = dict(zip(loader.epoch_order(0).tolist(), e0["xi"].tolist(), strict=True))
    by_pano1 = dict(zip(loader.epoch_order(1).tolist(), e1["xi"].tolist(), strict=True))
    assert by_pano0 == by_pano1
    assert len(set(by_pano0.values())) == 12


def test_test_split_without_randomness_is_the_plain_warp(source):
    loader = Loader(source, split="test", batch_size=2, xi_range=(0.3, 0.3), seed=0, epochs=1, **OPTS)
    (batch,) = list(loader)
    idx = source.split_indices("test")
    rgb, depth = source.load(int(idx[0]))
    f_rgb, f_depth, f_mask = fisheye_from_panorama(rgb, depth, float(np.float32(0.3)), **OPTS)
    np.testing.assert_allclose(batch["image"][0], (f_rgb - RGB_MEAN) / RGB_STD, atol=1e-6)
    np.testing.assert_array_equal(batch["depth"][0], f_depth)
    np.testing.assert_array_equal(batch["mask"][0], f_mask)


def test_errors_reach_the_consumer(source):
    class Broken:
        names, key = source.names, "broken"

        def split_indices(self, split):
            return source.split_indices(split)

        def load(self, i):
            raise ValueError(f"cannot read panorama {i}")

    loader = Loader(Broken(), batch_size=2, xi_range="low", **OPTS)
    with pytest.raises(ValueError, match="cannot read panorama"):
        next(loader)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(), "give a"),
        (dict(xi_range="nope"), "unknown"),
        (dict(xi_range="low", batch_size=0), "batch_size"),
        (dict(xi_range="low", batch_size=20), "fewer than one batch"),
        (dict(xi_range="low", xi_mode="epoch"), "xi_mode"),
        (dict(xi_range="low", augment="jitter"), "augment"),
        (dict(xi_range="low", split="val"), "split"),
        (dict(xi_range="low", epochs=0), "epochs"),
    ],
)
def test_bad_options(source, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Loader(source, **kwargs)


def test_bad_state(source):
    loader = Loader(source, batch_size=4, xi_range="low", seed=1, **OPTS)
    with pytest.raises(ValueError, match="seed"):
        loader.set_state({"epoch": 0, "batch": 0, "seed": 2})
    with pytest.raises(ValueError, match="batch_size"):
        loader.set_state({"epoch": 0, "batch": 0, "batch_size": 8})
    with pytest.raises(ValueError, match="out of range"):
        loader.set_state({"epoch": 0, "batch": 99})
    with pytest.raises(ValueError, match="not a Loader state"):
        loader.set_state({"step": 3})


def test_dropped_loader_stops_its_thread(source):
    import gc
    import threading
    import time

    before = {t for t in threading.enumerate() if t.name == "darswin-prefetch"}
    loader = Loader(source, batch_size=2, xi_range="low", prefetch=1, **OPTS)
    next(loader)
    del loader
    gc.collect()
    deadline = time.time() + 5
    while time.time() < deadline:
        alive = {t for t in threading.enumerate() if t.name == "darswin-prefetch" and t.is_alive()} - before
        if not alive:
            break
        time.sleep(0.05)
    assert not alive


def test_shards_partition_the_global_batch(source):
    whole = _take(Loader(source, batch_size=6, xi_range=(0.0, 1.0), seed=4, **OPTS), 3)
    parts = [
        _take(Loader(source, batch_size=2, xi_range=(0.0, 1.0), seed=4, shard=(i, 3), **OPTS), 3) for i in range(3)
    ]
    for b in range(3):
        for k in whole[b]:
            np.testing.assert_array_equal(np.concatenate([p[b][k] for p in parts]), whole[b][k])
    loader = Loader(source, batch_size=2, xi_range="low", shard=(1, 3), **OPTS)
    assert len(loader) == 2 and loader.get_state()["shard"] == [1, 3]
    with pytest.raises(ValueError, match="shard"):
        loader.set_state({"epoch": 0, "batch": 0, "shard": [0, 3]})
    with pytest.raises(ValueError, match="shard"):
        Loader(source, batch_size=2, xi_range="low", shard=(3, 3), **OPTS)


def test_load_npy_from_many_threads_at_once(tmp_path):
    # np.load parses the .npy header with ast.literal_eval, which CPython 3.11 does not make thread-safe (a
    # SystemError seen once in a loader thread); data.common.load_npy serialises it.
    import concurrent.futures

    from darswin_jax.data.common import load_npy

    arrays = [np.arange(i, i + 12, dtype=np.float32).reshape(3, 4) for i in range(8)]
    for i, a in enumerate(arrays):
        np.save(tmp_path / f"{i}.npy", a)
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda k: load_npy(tmp_path / f"{k % 8}.npy", mmap_mode="r"), range(2000)))
    assert all(np.array_equal(g, arrays[k % 8]) for k, g in enumerate(got))


def test_loader_draws_a_lens_per_sample(source):
    opts = dict(size=16, render_size=32)
    loader = Loader(source, split="test", batch_size=2, lens_family=KB, epochs=1, prefetch=1, **opts)
    batch = loader.make_batch(0, 0)
    curve = batch["xi"]
    assert isinstance(curve, lens.KannalaBrandt) and lens.lens_shape(curve) == (2,)
    assert curve.k1.dtype == np.float32 and np.all(curve.k3 == 0) and curve.k1[0] != curve.k1[1]
    for j, i in enumerate(loader.epoch_order(0)[:2]):
        one = lens.KannalaBrandt(*(float(getattr(curve, k)[j]) for k in ("k1", "k2", "k3", "k4")))
        _, depth, mask = render_sample(source, int(i), one, **opts)
        np.testing.assert_array_equal(batch["depth"][j], depth)  # the batch carries exactly the lens it rendered
        np.testing.assert_array_equal(batch["mask"][j], mask)
    state = loader.get_state()
    assert state["lens_family"] == KB and state["xi_range"] is None
    other = Loader(source, split="test", batch_size=2, lens_family="kb:-0.01..0.01,0,0,0", **opts)
    with pytest.raises(ValueError, match="lens_family"):
        other.set_state(state)
    fixed = Loader(source, split="test", batch_size=2, lens_family="equisolid", **opts).make_batch(0, 0)
    assert fixed["xi"] == lens.Equisolid()
    with pytest.raises(ValueError, match="not both"):
        Loader(source, split="test", batch_size=2, lens_family=KB, xi_range=(0.5, 0.7))
    with pytest.raises(ValueError, match="folds at"):
        Loader(source, split="test", batch_size=2, lens_family="kb:-0.3..0,0,0,0")


def test_a_lens_mixture_batch_carries_each_lens_as_its_equivalent_xi(source):
    from darswin_jax.lens_fit import equivalent_xi

    opts = dict(size=16, render_size=32, random_yaw=False, augment="none", epochs=1, prefetch=1)
    mixed = Loader(source, split="test", batch_size=2, lens_family="mix:1*equidistant", **opts).make_batch(0, 0)
    plain = Loader(source, split="test", batch_size=2, lens_family="equidistant", **opts).make_batch(0, 0)
    np.testing.assert_array_equal(mixed["image"], plain["image"])  # rendered through the drawn lens itself
    np.testing.assert_array_equal(mixed["depth"], plain["depth"])
    assert mixed["xi"].dtype == np.float32 and mixed["xi"].shape == (2,)
    np.testing.assert_allclose(mixed["xi"], float(equivalent_xi(lens.Equidistant())), rtol=1e-6)
    two = Loader(source, split="all", batch_size=14, lens_family="mix:1*equidistant|1*unified:0.0..0.5", **opts)
    xi = two.make_batch(0, 0)["xi"]
    eq = np.isclose(xi, float(equivalent_xi(lens.Equidistant())), rtol=1e-6)
    assert eq.any() and (~eq).any() and np.all(xi[~eq] <= 0.5)
    assert two.get_state()["lens_family"] == "mix:1.0*equidistant|1.0*unified:0.0..0.5"
