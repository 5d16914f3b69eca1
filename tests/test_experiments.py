"""darswin_jax.experiments: the θ-band breakdown of xi_zero and the summary of the learning rows."""

import csv
import json

import numpy as np
import pytest

from darswin_jax.experiments import learning, xi_zero


@pytest.mark.parametrize("xi", [0.0, 0.3, 1.0])
def test_pixel_theta_follows_the_unified_lens(xi):
    theta = xi_zero.pixel_theta(xi, size=64)
    assert theta.shape == (64, 64)
    inside = np.isfinite(theta)
    assert np.nanmax(theta) <= 87.5 + 1e-9 and np.nanmin(theta) >= 0
    # The closed form: r = f·sin θ / (cos θ + ξ) with the rim r = 1 at θ = 87.5°
    t = np.radians(theta[inside])
    rim = np.radians(87.5)
    focal = (xi + np.cos(rim)) / np.sin(rim)
    u = np.linspace(-1, 1, 64)
    r = np.hypot(u[None, :], u[:, None])[inside]
    np.testing.assert_allclose(focal * np.sin(t) / (np.cos(t) + xi), r, rtol=1e-5)  # float32 focal
    assert not inside[0, 0] and inside[32, 32]


def test_theta_band_metrics_shares_and_perfect_prediction():
    rng = np.random.default_rng(0)
    theta = xi_zero.pixel_theta(0.6, size=16)
    depth = rng.uniform(0.5, 7.0, (3, 16, 16)).astype(np.float32)
    mask = np.isfinite(theta)[None].repeat(3, 0)
    rows = xi_zero.theta_band_metrics(depth, depth, mask, theta)
    assert [r["theta_lo"] for r in rows] == list(xi_zero.THETA_BANDS_DEG[:-1])
    assert sum(r["pixel_share"] for r in rows) == pytest.approx(1.0)
    assert sum(r["pixels"] for r in rows) == mask.sum()
    for r in rows:
        if r["pixels"]:
            assert r["delta1"] == 1.0 and r["median_ratio"] == pytest.approx(1.0)
    # Twice the depth everywhere: δ1 is 0 and the median ratio 2 in every band
    for r in xi_zero.theta_band_metrics(2 * depth, depth, mask, theta):
        if r["pixels"]:
            assert r["delta1"] == 0.0 and r["median_ratio"] == pytest.approx(2.0)


def test_learning_summary_reads_the_logs_and_the_evaluation(tmp_path):
    run = tmp_path / "e0_base"
    (run / "eval").mkdir(parents=True)
    records = [{"step": s, "loss": 0.5 - s / 1000, "images_per_s": 40.0} for s in range(10, 110, 10)]
    records[-1].update(val_delta1=0.5, val_abs_rel=0.3)
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    (run / "eval" / "metrics.csv").write_text("xi,abs_rel,delta1\n0.6,0.25,0.61\n")
    out = learning.summarize(tmp_path, tmp_path / "out" / "summary", ["e0_base", "e4_lr3"])
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 1  # e4_lr3 has no run: left out
    row = rows[0]
    assert row["name"] == "e0_base" and float(row["val_delta1_100"]) == 0.5
    assert float(row["test_delta1_xi0.6"]) == 0.61 and float(row["test_abs_rel_xi0.6"]) == 0.25
    # The mean loss of the steps after the last 50: steps 60..100 → 0.5 - 0.08 on average
    assert float(row["loss_last50"]) == pytest.approx(0.42)
    assert (tmp_path / "out" / "summary.png").stat().st_size > 1000
    assert learning.curve(run, tmp_path / "curve.png", floor_delta1=0.44).stat().st_size > 1000


def test_scale_aligned_metrics_remove_exactly_a_per_image_scale():
    """A prediction that is the truth times a per-image constant scores δ1 1 and AbsRel 0 once median-scaled, and
    the ratio is that constant's inverse; as predicted, AbsRel is the mean |c − 1|."""
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 8.0, (3, 16, 16)).astype(np.float32)
    mask = np.ones_like(depth, bool)
    mask[:, :2] = False  # pixels outside the FOV take no part
    scale = np.array([0.5, 1.0, 2.0], np.float32)
    pred = depth * scale[:, None, None]
    pred[:, :2] = 100.0
    raw, aligned, ratio = learning.scale_aligned_metrics(pred, depth, mask)
    np.testing.assert_allclose(ratio, 1 / scale, rtol=1e-6)
    assert aligned["delta1"] == 1.0 and aligned["abs_rel"] < 1e-6
    np.testing.assert_allclose(raw["abs_rel"], np.mean(np.abs(scale - 1)), rtol=1e-5)
    np.testing.assert_allclose(raw["delta1"], 1 / 3, rtol=1e-6)


def test_warp_to_lens_is_the_identity_for_one_lens_and_follows_the_rays():
    from darswin_jax.data.fisheye import fisheye_from_panorama

    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 7.0, (2, 32, 32)).astype(np.float32)
    theta = xi_zero.pixel_theta(0.6, size=32)
    same = xi_zero.warp_to_lens(depth, 0.6, 0.6)
    inside = np.isfinite(theta)
    np.testing.assert_array_equal(same[:, inside], depth[:, inside])
    assert np.all(same[:, ~inside] == 0)
    # A depth that varies with the ray only (here: elevation rows of a panorama) warps from one lens to another as
    # the other lens renders it, up to the nearest-pixel lookup at the edges of its bands.
    h = 256
    rows = np.linspace(1.0, 7.0, h, dtype=np.float32)[:, None].repeat(2 * h, 1)
    rgb = np.zeros((h, 2 * h, 3), np.uint8)
    renders = {x: fisheye_from_panorama(rgb, rows, x, size=64, render_size=64)[1] for x in (0.0, 0.6)}
    warped = xi_zero.warp_to_lens(renders[0.6][None], 0.6, 0.0)[0]
    valid = (renders[0.0] > 0) & (warped > 0)
    assert valid.mean() > 0.6
    assert np.median(np.abs(warped[valid] / renders[0.0][valid] - 1)) < 0.02


def test_output_path_fits_depth_maps_below_the_image_blind_floor(tmp_path):
    """The output path (free tokens → final expansion → cell unprojection → head) fits given depth maps: within a
    few hundred Adam steps its SILog falls far below that of the maps' own per-pixel mean (which no image-blind
    output beats) and δ1 rises above the mean map's."""
    from darswin_jax.data import open_source

    source = open_source(None, count=12, height=64, cache=tmp_path / "cache", progress=False)
    rows = learning.fit_output_path(0.6, num_images=3, steps=200, lr=1e-2, log_every=100, source=source,
                                    render_size=128)  # fmt: skip
    assert [r["step"] for r in rows] == [0, 100, 200]
    first, last = rows[0], rows[-1]
    assert last["silog"] < 0.5 * last["floor_silog"] < first["silog"]
    assert last["delta1"] > max(0.9, last["floor_delta1"])


def test_theta_bands_of_a_baseline_run(tmp_path, monkeypatch, capsys):
    """xi_zero's θ-band breakdown reads any depth model's run (here the CNN U-Net's): the bands hold every valid
    pixel, and the roughness column, which needs a polar grid, is empty; the decoder check, which needs
    DarSwin-Unet's encoder, is refused by name."""
    from darswin_jax.train.cli import train_main

    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "cnn"
    argv = ["--model", "cnn-unet", "--xi-band", "medium", "--steps", "2", "--batch-size", "2", "--panoramas", "12",
            "--render-size", "64", "--val-images", "0", "--no-progress", "--init-from", "none",
            "--workdir", str(run)]  # fmt: skip
    assert train_main(argv) == 0
    out = tmp_path / "bands.csv"
    assert xi_zero.main(["--workdir", str(run), "--xi", "0.6", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [float(r["theta_lo"]) for r in rows] == list(xi_zero.THETA_BANDS_DEG[:-1])
    assert sum(float(r["pixel_share"]) for r in rows) == pytest.approx(1.0)
    assert all(r["sample_roughness"] == "nan" for r in rows)
    with pytest.raises(SystemExit):
        xi_zero.main(["--workdir", str(run), "--xi", "0.6", "--out", str(out), "--decoder-check", "0.6"])
    assert "is a cnn-unet run" in capsys.readouterr().err
