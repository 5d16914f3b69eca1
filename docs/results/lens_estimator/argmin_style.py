"""The plumb-line cost alone as a lens estimate: the candidate of least cost (`plumb.edge_curvature_cost`, the
estimator's features without its MLP) on every test image of a scene style at ξ = 0, 0.3, 0.6, 1.

    python docs/results/lens_estimator/argmin_style.py heldout   # or classic; argmin_style.txt holds both
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from darswin_jax import data, plumb
from darswin_jax.models.lens_estimator import CANDIDATES

style = sys.argv[1]
src = data.open_source(None, style=style, progress=False)
cands = jnp.asarray(CANDIDATES)


@jax.jit
def est(img):
    def one(im):
        E = plumb.edge_elements(im.mean(-1), sigma=2.0, count=8192)
        return plumb.edge_curvature_cost(E, cands, fov_deg=175.0, tau=0.006)

    return jax.vmap(one)(img)


for xi in (0.0, 0.3, 0.6, 1.0):
    t = data.test_set(src, xi, size=256, render_size=512)
    J = np.concatenate([np.asarray(est(jnp.asarray(t["image"][i : i + 15]))) for i in range(0, len(t["image"]), 15)])
    e = np.asarray(CANDIDATES)[J.argmin(1)]
    mae, mean, median = np.abs(e - xi).mean(), e.mean(), np.median(e)
    print(style, xi, f"argmin mae {mae:.3f} mean {mean:.2f} median {median:.2f}", flush=True)
