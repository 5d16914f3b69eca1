"""Naming and pointing at a new training run; the run directory itself is `darswin_jax.rundir` (run.json, layout)
and `darswin_jax.models.io` (building, saving and loading its model), re-exported here for the training code."""

from __future__ import annotations

import pathlib
import time

from darswin_jax._atomic import atomic_path
from darswin_jax.models.io import MODELS, build_model, knn_tables, load_run
from darswin_jax.rundir import LATEST, RUNS_DIR, RunConfig, checkpoint_dir, load_run_config, resolve_workdir

__all__ = [
    "LATEST",
    "MODELS",
    "RUNS_DIR",
    "RunConfig",
    "build_model",
    "checkpoint_dir",
    "default_workdir",
    "knn_tables",
    "load_run",
    "load_run_config",
    "point_latest",
    "resolve_workdir",
]


def default_workdir(
    model: str, band: str | None, xi_range: tuple[float, float] | None, lens_family: str | None = None
) -> pathlib.Path:
    """runs/<model>-<band>-<UTC time>, e.g. runs/darswin-unet-medium-20261212-171500 (the family's name, e.g.
    runs/darswin-unet-kb-..., for a lens-family run)."""
    if lens_family is not None:
        tag = lens_family.partition(":")[0]
    else:
        tag = band if band else f"xi{xi_range[0]:g}-{xi_range[1]:g}"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    path = RUNS_DIR / f"{model}-{tag}-{stamp}"
    n = 1
    while path.exists():
        path = RUNS_DIR / f"{model}-{tag}-{stamp}-{n}"
        n += 1
    return path


def point_latest(workdir: pathlib.Path) -> None:
    """Make <parent>/latest a relative symlink to `workdir` (atomically: a temporary link renamed over it)."""
    with atomic_path(workdir.parent / LATEST) as tmp:
        tmp.symlink_to(workdir.name)
