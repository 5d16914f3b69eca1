"""The estimator's ξ error per test set for two lens-estimator runs (the estimator alone, no depth model): the 21 ξ
sets of evaluate.py --all-xi and lens_estimation.auto_test_lenses(), rendered as the default depth run's test sets.

    python docs/results/lens_estimator/heads.py DEPTH_RUN LENS_RUN [LENS_RUN ...] > heads.txt
"""

import sys

import numpy as np

from darswin_jax import data, lens
from darswin_jax.lens_fit import equivalent_xi
from darswin_jax.models.io import load_run
from darswin_jax.train import lens_estimation
from darswin_jax.train.evaluate import benchmark_render_options


def main(depth_run: str, *lens_runs: str) -> None:
    _, _, run, _ = load_run(depth_run)
    source = data.open_source(run.data, progress=False, **run.data_options)
    render = benchmark_render_options(run)
    sets = [(f"xi={x:.2f}", float(x)) for x in np.round(np.linspace(0, 1, 21), 2)] + lens_estimation.auto_test_lenses()
    tests = [(label, curve, data.test_set(source, curve, **render)["image"]) for label, curve in sets]
    fov, size = render.get("fov_deg", lens.DEFAULT_FOV_DEG), render.get("size", 64)
    print("run", "set", "xi_true", "xi_est_mean", "xi_mae", "radius_px", sep=",")
    for path in lens_runs:
        predictor = lens_estimation.load_estimator(path)[0]
        for label, curve, images in tests:
            true = lens.as_lens(curve)
            xi_true = float(equivalent_xi(true, fov))
            xi_hat = lens_estimation.predict_lens(predictor, images)
            px = lens_estimation.ring_error_px(xi_hat, true, fov_deg=fov, size=size)
            print(path, label, f"{xi_true:.3f}", f"{xi_hat.mean():.3f}", f"{np.abs(xi_hat - xi_true).mean():.3f}",
                  f"{px.mean():.3f}", sep=",")  # fmt: skip
        sys.stdout.flush()


if __name__ == "__main__":
    main(*sys.argv[1:])
