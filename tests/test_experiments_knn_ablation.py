"""experiments.knn_ablation: the k-NN reconstruction ablation on minimal settings."""

import csv

import jax.numpy as jnp
import numpy as np
import pytest

from darswin_jax import knn
from darswin_jax.experiments import knn_ablation


def _maps(n=2, size=64, seed=0):
    rng = np.random.default_rng(seed)
    u = np.linspace(-1, 1, size)
    x, y = np.meshgrid(u, u)
    inside = np.hypot(x, y) <= 0.9
    freq = rng.uniform(3, 6, (n, 1, 1))
    depth = (3 + np.sin(freq * x[None] * 3) * np.cos(freq * y[None] * 2)).astype(np.float32)
    return {"depth": depth * inside, "mask": np.broadcast_to(inside, depth.shape).copy(),
            "xi": np.full(n, 0.25, np.float32)}  # fmt: skip


@pytest.mark.slow
def test_knn_reconstruction_of_a_constant_map_is_exact_away_from_the_rim():
    depth = jnp.full((64, 64), 2.5, jnp.float32)
    for name in ("4x4", "8x4"):  # (each setting compiles twice: a few seconds each)
        spp = knn_ablation._samples_per_patch(name)
        rec = np.asarray(knn_ablation.reconstruct(depth, 0.25, samples_per_patch=spp))
        table = knn.knn_table(0.25, samples_per_patch=spp)
        np.testing.assert_allclose(rec, knn_ablation.reconstruct(depth, 0.25, table, samples_per_patch=spp))
        r = np.hypot(*np.meshgrid(np.arange(64) - 31.5, np.arange(64) - 31.5))
        np.testing.assert_allclose(rec[r < 28], 2.5, rtol=1e-6, err_msg=name)


@pytest.mark.slow
def test_knn_ablation_rows_errors_and_markdown():
    rows = knn_ablation.run_ablation(_maps(), settings=("4x4", "25x4"), repeats=1)
    assert [r["samples_per_patch"] for r in rows] == ["4x4", "25x4"]
    assert [(r["rings"], r["azimuths"]) for r in rows] == [(64, 256), (400, 256)]
    for r in rows:
        assert r["images"] == 2 and r["ms_sample_unproject"] > 0 and r["ms_with_table"] > 0
        assert r["mae_pct_of_max"] == pytest.approx(100 * r["mae_m"] / 8.0)
    assert rows[1]["mae_pct_of_mean"] < rows[0]["mae_pct_of_mean"]  # more rings, a finer reconstruction
    # 4x4 always has a 2 x 2 cell around a pixel; 25x4's rings crowd so that 4 rings of one azimuth are nearest
    assert rows[0]["one_azimuth_share_middle"] == 0 and rows[1]["one_azimuth_share_middle"] > 0.5
    assert (rows[0]["paper_mae_pct"], rows[0]["paper_ms"]) == (4.09, 3.1)
    table = knn_ablation.markdown_table(rows, device="CPU")
    assert table.count("\n| 4x4 |") == 1 and "| 4.09 | 3.1 |" in table and "| 0.80 | 10.3 |" in table


def test_knn_errors_normalisations():
    depth = np.full((1, 4, 4), 2.0, np.float32)
    mask = np.ones((1, 4, 4), bool)
    mask[0, 0, 0] = False
    rec = depth + 0.1
    rec[0, 0, 0] = 100.0  # an invalid pixel does not count
    err = knn_ablation.reconstruction_errors(rec, depth, mask)
    assert err["mae_m"] == pytest.approx(0.1) and err["mae_pct_of_mean"] == pytest.approx(5.0)
    assert err["rel_err_pct"] == pytest.approx(5.0) and err["mae_pct_of_max"] == pytest.approx(1.25)


@pytest.mark.slow
def test_knn_ablation_command(tmp_path, monkeypatch, capsys):
    import darswin_jax.data as data

    small = data.ProceduralSource(count=10, height=32, cache=tmp_path / "cache")
    monkeypatch.setattr(data, "open_source", lambda path=None, **kw: small)
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    argv = ["--out", str(tmp_path / "out"), "--num-images", "1", "--only", "8x4", "--repeats", "1"]
    assert knn_ablation.main([*argv, "--render-size", "64"]) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "knn_ablation.csv").open()))
    assert [r["samples_per_patch"] for r in rows] == ["8x4"] and float(rows[0]["paper_mae_pct"]) == 2.36
    assert "| 8x4 | 128 x 256 |" in (tmp_path / "out" / "knn_ablation.md").read_text()
    assert "wrote" in capsys.readouterr().out
