"""darswin_jax.level: levelling a tilted fisheye by its camera's pitch and roll, against the renderer (the same room
seen by a tilted and by a level camera), closed forms (no tilt, a pure roll) and a round trip; bad input."""

import math

import numpy as np
import pytest

from darswin_jax import lens, level
from darswin_jax.data import procedural, scenes
from darswin_jax.data.fisheye import fisheye_from_panorama


@pytest.mark.parametrize("curve", [0.6, lens.Equisolid()], ids=["xi0.6", "equisolid"])
def test_the_levelled_tilted_render_is_the_level_render(curve):
    """heldout-level draws heldout's rooms through a level camera: the tilted fisheye, levelled by its scene's pitch
    and roll, must show the level one's depth (the exact ray distances) wherever it has a source."""
    for seed in (1, 2):  # tilts of (11.1°, −7.9°) and (7.5°, 11.0°)
        tilted, flat = (scenes.random_scene((0, seed), name) for name in ("heldout", "heldout-level"))
        pitch, roll = tilted.factors["pitch_deg"], tilted.factors["roll_deg"]
        assert math.hypot(pitch, roll) > 10
        # rendered at 512 and resized to 64, as the test sets are (their pixel grid is level's)
        _, d_tilted, m_tilted = fisheye_from_panorama(*procedural.render_panorama(tilted, 192), curve, size=64,
                                                      render_size=512)  # fmt: skip
        _, d_level, m_level = fisheye_from_panorama(*procedural.render_panorama(flat, 192), curve, size=64,
                                                    render_size=512)  # fmt: skip
        got, valid = level.level_image(d_tilted, curve, pitch, roll)
        inside, _ = level.level_image(m_tilted.astype(np.float32), curve, pitch, roll)
        ok = valid & m_level & (inside > 0.999)  # away from invalid depth, where bilinear mixes in zeros
        assert 0.75 < valid[m_level].mean() < 0.99  # a crescent of the level view has no source
        rel = np.abs(got[ok] - d_level[ok]) / d_level[ok]
        assert np.median(rel) < 0.005 and np.percentile(rel, 90) < 0.03, (np.median(rel), np.percentile(rel, 90))
        wrong, v2 = level.level_image(d_tilted, curve, -pitch, -roll)  # the tilt undone the wrong way round
        assert np.median(np.abs(wrong - d_level)[v2 & m_level] / d_level[v2 & m_level]) > 0.1
        back, covered = level.level_depth_back(d_level, curve, pitch, roll)  # and the level depth onto the tilt
        ok = covered & m_tilted
        assert np.median(np.abs(back[ok] - d_tilted[ok]) / d_tilted[ok]) < 0.005


def test_no_tilt_is_the_identity_and_a_roll_turns_the_image():
    j = np.arange(64, dtype=np.float64)
    t = (2 * j + 1) / 64 - 1  # pixel centres in units of the circle's radius
    u, v = np.meshgrid(t, t)
    circle = np.hypot(u, v) <= 1.0
    for back in (False, True):
        rows, cols, valid = level.level_maps(0.8, 0.0, 0.0, size=64, back=back)
        assert np.all(valid[circle])
        np.testing.assert_allclose(rows[circle], np.broadcast_to(j[:, None], rows.shape)[circle], atol=1e-4)
        np.testing.assert_allclose(cols[circle], np.broadcast_to(j[None, :], cols.shape)[circle], atol=1e-4)
    # A roll q: the level pixel at image angle φ reads the tilted image at φ + q, at the same radius.
    q = 17.0
    rows, cols, valid = level.level_maps(lens.Equidistant(), 0.0, q, size=64)
    r, phi = np.hypot(u, v), np.arctan2(v, u) + math.radians(q)
    np.testing.assert_allclose(cols[circle], ((r * np.cos(phi) + 1) * 32 - 0.5)[circle], atol=1e-3)
    np.testing.assert_allclose(rows[circle], ((r * np.sin(phi) + 1) * 32 - 0.5)[circle], atol=1e-3)
    assert np.all(valid[circle])  # a roll keeps the whole circle


def test_zero_tilt_levelling_changes_nothing_and_a_round_trip_keeps_smooth_depth():
    rng = np.random.default_rng(0)
    image = rng.uniform(size=(64, 64, 3)).astype(np.float32)
    out, valid = level.level_image(image, 0.3, 0.0, 0.0)
    np.testing.assert_array_equal(out[valid], image[valid])
    fill = np.array([-1.0, -2.0, -3.0], np.float32)  # the crescent without a source takes the fill (per channel)
    out, valid = level.level_image(image, 0.3, 15.0, 0.0, fill=fill)
    t = (2 * np.arange(64) + 1) / 64 - 1
    crescent = ~valid & (np.hypot(t[:, None], t[None, :]) <= 1)
    assert crescent.sum() > 50 and np.all(out[crescent] == fill) and np.all(out[valid] >= 0)
    t = (2 * np.arange(64) + 1) / 64 - 1
    u, v = np.meshgrid(t, t)
    depth = (2.0 + u + 0.5 * v**2).astype(np.float32)
    levelled, valid = level.level_image(depth, 0.3, 12.0, -8.0)
    back, covered = level.level_depth_back(levelled, 0.3, 12.0, -8.0)
    # each pixel's round trip through bilinear samples of a smooth map, away from the level view's empty crescent
    inner, _ = level.level_depth_back(valid.astype(np.float32), 0.3, 12.0, -8.0)
    ok = covered & (inner > 0.999)
    assert ok[np.hypot(u, v) <= 1].mean() > 0.65
    # two bilinear resamplings (cv2's 1/32-px weights); at the rim's half-pixel slack the edge pixel is repeated
    rel = np.abs(back[ok] - depth[ok]) / depth[ok]
    assert np.median(rel) < 1e-3 and rel.max() < 0.03, (np.median(rel), rel.max())


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="pitch_deg must be a finite angle within ±90°"):
        level.level_maps(0.5, 120.0, 0.0)
    with pytest.raises(ValueError, match="roll_deg"):
        level.level_maps(0.5, 0.0, float("nan"))
    with pytest.raises(ValueError, match="square"):
        level.level_image(np.zeros((64, 48, 3)), 0.5, 5.0, 0.0)
    with pytest.raises(ValueError, match="square"):
        level.level_depth_back(np.zeros((2, 64, 64)), 0.5, 5.0, 0.0)
    with pytest.raises(ValueError, match="one lens"):
        level.level_maps(lens.UnifiedLens(np.array([0.2, 0.4])), 5.0, 0.0)
    with pytest.raises(ValueError, match="xi"):
        level.level_maps(-0.5, 5.0, 0.0)
