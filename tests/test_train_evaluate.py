"""darswin_jax.train.evaluate: the learning-curve figure that evaluate.py writes beside the metrics."""

import json

import numpy as np

from darswin_jax.train.evaluate import plot_training_curve


def test_training_curve_is_drawn_from_the_runs_log_and_skipped_without_validation(tmp_path):
    records = [{"step": s, "loss": 0.5 - s / 1000, "images_per_s": 40.0} for s in range(10, 110, 10)]
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert plot_training_curve(tmp_path, tmp_path / "curve.png") is None  # no validation row yet
    records[4].update(val_delta1=0.4, val_abs_rel=0.35)
    records[-1].update(val_delta1=0.5, val_abs_rel=0.3)
    (tmp_path / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    out = plot_training_curve(tmp_path, tmp_path / "sub" / "curve.png", floor_delta1=0.44)
    assert out == tmp_path / "sub" / "curve.png"
    import matplotlib.image

    img = matplotlib.image.imread(out)
    assert img.shape[:2] == (440, 1210)  # 11 x 4 in at 110 dpi
    assert np.ptp(img[..., :3]) > 0.5  # something is drawn, not a blank canvas
    assert plot_training_curve(tmp_path / "missing", tmp_path / "x.png") is None
