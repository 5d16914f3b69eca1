"""The plumb-line cost alone as a lens estimate: the candidate of least cost (`plumb.edge_curvature_cost`, the
estimator's features without its MLP) on every test image of a scene style at ξ = 0, 0.3, 0.6, 1.

    python docs/results/lens_estimator/argmin_style.py heldout   # or classic; argmin_style.txt holds both
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import data, plumb
from darswin_jax.models.lens_estimator import estimator_config

style = sys.argv[1]
src = data.open_source(None, style=style, progress=False)
config = estimator_config("default")  # the estimator's own edges, blur, τ and candidates


@jax.jit
def est(img):
    def one(im):
        E = plumb.edge_elements(im.mean(-1), sigma=config.edge_sigma, count=config.edges)
        return plumb.edge_curvature_cost(E, config.candidates, fov_deg=config.fov_deg, tau=config.tau)

    return jax.vmap(one)(img)


for xi in (0.0, 0.3, 0.6, 1.0):
    t = data.test_set(src, xi, size=config.image_size, render_size=2 * config.image_size)
    J = np.concatenate([np.asarray(est(jnp.asarray(t["image"][i : i + 15]))) for i in range(0, len(t["image"]), 15)])
    e = np.asarray(config.candidates)[J.argmin(1)]
    mae, mean, median = np.abs(e - xi).mean(), e.mean(), np.median(e)
    print(style, xi, f"argmin mae {mae:.3f} mean {mean:.2f} median {median:.2f}", flush=True)
