"""Conventions every public geometric function keeps: the same result plain, under jit and under vmap over ξ."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import darswin_jax as dj

XIS = (0.0, 0.37, 1.0)
IMAGE = np.random.default_rng(0).uniform(size=(64, 64, 3)).astype(np.float32)


def _kb(x):
    return dj.KannalaBrandt(0.05 * x, -0.01 * x, 0.002 * x, -0.0002 * x)


# name → function of one scalar ξ returning an array
FUNCTIONS = {
    "unified_radius": lambda xi: dj.unified_radius(jnp.linspace(0.0, 1.5, 9), xi),
    "unified_angle": lambda xi: dj.unified_angle(jnp.linspace(0.0, 3.0, 9), xi),
    "focal_for_fov": lambda xi: dj.focal_for_fov(xi),
    "ring_radii": lambda xi: dj.ring_radii(xi),
    "polar_grid": lambda xi: dj.polar_grid(xi),
    "sample_polar": lambda xi: dj.sample_polar(IMAGE, xi),
    "knn_table": lambda xi: dj.knn_table(xi),
    "cell_table": lambda xi: dj.cell_table(xi),
    "sparsity": lambda xi: dj.sparsity(xi),
    # A Kannala-Brandt lens whose coefficients follow the scalar: the lens is the traced, vmapped input.
    "kb_angle": lambda xi: _kb(xi).angle(jnp.linspace(0.0, 1.5, 9)),
    "kb_ring_radii": lambda xi: dj.ring_radii(_kb(xi)),
    "kb_knn_table": lambda xi: dj.knn_table(_kb(xi)),
    "kb_cell_table": lambda xi: dj.cell_table(_kb(xi)),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_plain_jit_vmap_agree(name):
    fn = FUNCTIONS[name]
    plain = np.stack([np.asarray(fn(xi)) for xi in XIS])
    jitted = np.stack([np.asarray(jax.jit(fn)(jnp.float32(xi))) for xi in XIS])
    mapped = np.asarray(jax.jit(jax.vmap(fn))(jnp.asarray(XIS, jnp.float32)))
    if plain.dtype.kind == "i":  # index tables: equal up to ties, so compare the sets per pixel
        np.testing.assert_array_equal(np.sort(jitted, -1), np.sort(mapped, -1))
        assert (np.sort(plain, -1) == np.sort(mapped, -1)).mean() > 0.999
    else:
        np.testing.assert_allclose(jitted, plain, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(mapped, plain, rtol=1e-5, atol=1e-5)


def test_public_names():
    for name in dj.__all__:
        assert hasattr(dj, name), name
    for name in (
        "unified_radius",
        "unified_angle",
        "ring_angles",
        "polar_grid",
        "sample_polar",
        "knn_table",
        "cell_table",
        "g_objective",
        "search_g_params",
        "unproject",
        "bilinear",
    ):
        assert name in dj.__all__
