"""The lens estimator on photometrically changed copies of the classic test sets (ξ = 0.3, 0.6, 1): half the
contrast, a gamma of 2.2, and Gaussian noise of 0.02 (about 5 of 255 grey levels, as a camera adds) inside the
image circle. The lens is geometry: none of these should move the estimate.

    python docs/results/lens_estimator/robustness.py runs/lens-estimator   # robustness.txt
"""

import sys

import numpy as np

from darswin_jax import data
from darswin_jax.data.common import denormalize_rgb, normalize_rgb
from darswin_jax.train.lens_estimation import load_estimator, predict_lens


def noisy(rgb):
    inside = rgb.sum(-1, keepdims=True) > 0
    return np.clip(rgb + np.random.default_rng(0).normal(0.0, 0.02, rgb.shape) * inside, 0.0, 1.0)


CHANGES = {
    "as rendered": lambda rgb: rgb,
    "contrast x0.5": lambda rgb: 0.5 * rgb + 0.25 * (rgb.sum(-1, keepdims=True) > 0),
    "gamma 2.2": lambda rgb: np.clip(rgb, 0.0, 1.0) ** 2.2,
    "noise 0.02": noisy,
}

source = data.open_source(None, progress=False)
estimator = load_estimator(sys.argv[1])
size = estimator[1].image_size
for xi in (0.3, 0.6, 1.0):
    rgb = denormalize_rgb(data.test_set(source, xi, size=size, render_size=2 * size)["image"])
    for name, change in CHANGES.items():
        guess = predict_lens(estimator[0], normalize_rgb(change(rgb)))
        print(f"xi {xi}  {name:14s} mean estimate {guess.mean():.2f}  mean |error| {np.abs(guess - xi).mean():.3f}")
