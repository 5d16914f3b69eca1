"""darswin-jax: DarSwin-Unet (WACV 2025) in JAX / Flax NNX.

The geometric core is importable on its own: lens curves (the unified model's ξ or any `RadialLens`: equidistant,
equisolid, stereographic, OpenCV's Kannala-Brandt fisheye, the radial parts of the MEI and WoodScape models), g(θ)
sample rings, the polar sample grid, the bilinear image gather and the exact k-NN unprojection tables. All are pure,
jit-compiled and vmap over a batch of lenses.

    >>> import jax, darswin_jax as dj
    >>> grid = dj.polar_grid(0.5)                       # (400, 256, 2) px offsets (row, col)
    >>> polar = jax.vmap(dj.sample_polar)(images, xis)  # (B, 400, 256, 3)
    >>> tables = jax.vmap(dj.knn_table)(xis)            # (B, 4096, 4) int32

`darswin_jax.level` levels a tilted fisheye by its camera's pitch and roll (its gravity). The network lives in
`darswin_jax.models`, the data pipeline in `darswin_jax.data`, training and evaluation in `darswin_jax.train`.
"""

import warnings

# `python -m darswin_jax.sampling search` (and the other module commands) run a module that this package has already
# imported; runpy's warning about that is harmless here.
warnings.filterwarnings("ignore", message=r"'darswin_jax\..*' found in sys.modules", category=RuntimeWarning)

from darswin_jax.calibration import lens_from_opencv  # noqa: E402
from darswin_jax.camera import Camera, read_calibration, remap_to_radial  # noqa: E402
from darswin_jax.gather import bilinear  # noqa: E402
from darswin_jax.knn import cell_table, knn_table, unproject  # noqa: E402
from darswin_jax.lens import (  # noqa: E402
    Equidistant,
    Equisolid,
    KannalaBrandt,
    RadialLens,
    Stereographic,
    ThetaPolynomial,
    UnifiedLens,
    UnifiedPolynomial,
    as_lens,
    check_lens,
    focal_for_fov,
    register_lens,
    unified_angle,
    unified_radius,
)
from darswin_jax.sampling import (  # noqa: E402
    G_PAPER,
    G_PUBLISHED,
    GParams,
    g_function,
    g_objective,
    polar_grid,
    ring_angles,
    ring_radii,
    sample_gaps,
    sample_polar,
    search_g_params,
    sparsity,
)

__version__ = "0.1.0"

__all__ = [
    "G_PAPER",
    "G_PUBLISHED",
    "Camera",
    "Equidistant",
    "Equisolid",
    "GParams",
    "KannalaBrandt",
    "RadialLens",
    "Stereographic",
    "ThetaPolynomial",
    "UnifiedLens",
    "UnifiedPolynomial",
    "as_lens",
    "bilinear",
    "cell_table",
    "check_lens",
    "focal_for_fov",
    "g_function",
    "g_objective",
    "knn_table",
    "lens_from_opencv",
    "polar_grid",
    "read_calibration",
    "register_lens",
    "remap_to_radial",
    "ring_angles",
    "ring_radii",
    "sample_gaps",
    "sample_polar",
    "search_g_params",
    "sparsity",
    "unified_angle",
    "unified_radius",
    "unproject",
]
