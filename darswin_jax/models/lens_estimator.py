"""The lens estimator: plumb-line evidence and ring statistics read off a fisheye, and a small MLP that turns them
into the lens as the equivalent unified ξ (`lens_fit.equivalent_xi`: the unified lens whose curve, normalised at the
FOV rim, is closest to the camera's).

The image is the fisheye as every model here reads it: the `fov_deg` circle inscribed in the square input, black
outside. From its grey image (the channels' mean) come two fixed, parameter-free feature sets (`darswin_jax.plumb`):
the plumb-line cost of each candidate ξ (how well the strongest edges fit straight lines of the world through that
lens; rescaled to [0, 1] over the candidates) and, per ring of the image at a few blurs, how radial the edge
orientations are and how strong. BatchNorm, two GELU layers and a softplus read ξ >= 0 from them; gradients stop at
the features. Docs: docs/lenses.md#without-a-calibration-the-lens-estimator.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from darswin_jax import lens, plumb

__all__ = [
    "CANDIDATES",
    "ESTIMATOR_CONFIGS",
    "LensEstimator",
    "LensEstimatorConfig",
    "estimator_config",
    "lens_features",
]

# The candidate lenses of the plumb-line cost: steps of 0.05 over [0, 1], where the curves differ most, coarser to 3.
CANDIDATES = tuple(round(0.05 * i, 2) for i in range(21)) + (1.2, 1.4, 1.7, 2.0, 2.5, 3.0)


@dataclasses.dataclass(frozen=True)
class LensEstimatorConfig:
    """The estimator's input size and features (blurs in pixels of that input) and its MLP's width."""

    image_size: int = 256
    in_chans: int = 3
    fov_deg: float = lens.DEFAULT_FOV_DEG
    candidates: tuple[float, ...] = CANDIDATES
    edges: int = 8192  # the strongest edge pixels the plumb-line cost reads
    edge_sigma: float = 2.0
    tau: float = 0.006  # px⁻¹: a curvature residual above it counts as an edge that is no straight line
    ring_sigmas: tuple[float, ...] = (1.0, 2.0, 4.0)
    rings: int = 16
    hidden: int = 64
    bn_momentum: float = 0.9
    bn_eps: float = 1e-5

    def validate(self) -> LensEstimatorConfig:
        name = "LensEstimatorConfig"
        if self.hidden < 1 or self.rings < 1 or self.edges < 1 or self.in_chans < 1:
            raise ValueError(f"{name}: hidden, rings, edges and in_chans must be positive, got {self.hidden}, "
                             f"{self.rings}, {self.edges}, {self.in_chans}")  # fmt: skip
        if (
            not self.candidates
            or any(c < 0 for c in self.candidates)
            or list(self.candidates) != sorted(set(self.candidates))
        ):
            raise ValueError(f"{name}: candidates must be increasing ξ >= 0, got {self.candidates}")
        sigmas = (self.edge_sigma, *self.ring_sigmas)
        if not self.ring_sigmas or min(sigmas) <= 0 or self.tau <= 0:
            raise ValueError(f"{name}: the blurs (edge_sigma, ring_sigmas) and tau must be positive")
        if self.edges > self.image_size**2:
            raise ValueError(f"{name}: edges {self.edges} exceeds the {self.image_size}² pixels of the input")
        widest = 3.0 * max(sigmas) + 4.0
        if self.image_size < 4 * widest:
            raise ValueError(f"{name}: image_size {self.image_size} is too small for a blur of {max(sigmas)} px "
                             f"(at least {int(4 * widest + 1)} px)")  # fmt: skip
        lens.check_lens(0.0, self.fov_deg)
        return self


ESTIMATOR_CONFIGS: dict[str, LensEstimatorConfig] = {
    "default": LensEstimatorConfig(),
    # tests: a model in seconds
    "tiny": LensEstimatorConfig(
        image_size=48,
        edges=256,
        edge_sigma=1.0,
        ring_sigmas=(1.0,),
        rings=4,
        hidden=16,
        candidates=(0.0, 0.25, 0.5, 0.75, 1.0, 2.0, 3.0),
    ),
}


def estimator_config(name: str = "default", **overrides: Any) -> LensEstimatorConfig:
    """The named estimator configuration with fields overridden; validated."""
    from darswin_jax.models.baseline_config import named_config

    return named_config(ESTIMATOR_CONFIGS, name, overrides, "the lens estimator")


def lens_features(gray: jax.Array, config: LensEstimatorConfig) -> jax.Array:
    """The estimator's fixed features of one (S, S) grey fisheye: the plumb-line cost of each candidate, rescaled
    to [0, 1], then the ring statistics at each blur → (len(candidates) + 3 · rings · len(ring_sigmas),)."""
    edges = plumb.edge_elements(gray, sigma=config.edge_sigma, count=config.edges)
    cost = plumb.edge_curvature_cost(edges, config.candidates, fov_deg=config.fov_deg, tau=config.tau)
    cost = (cost - cost.min()) / (cost.max() - cost.min() + 1e-6)
    rings = [plumb.ring_orientation(gray, sigma=s, rings=config.rings) for s in config.ring_sigmas]
    return jnp.concatenate([cost, *rings])


class LensEstimator(nnx.Module):
    """(image (B, S, S, Cin) normalised[, lens]) → the equivalent unified ξ (B,) >= 0. A lens argument is accepted
    (every model here is called as model(image, lens)) and ignored: the estimator is what finds it."""

    def __init__(self, config: LensEstimatorConfig, *, rngs: nnx.Rngs):
        config.validate()
        self.config = config
        width = len(config.candidates) + 3 * config.rings * len(config.ring_sigmas)
        self.norm = nnx.BatchNorm(width, momentum=config.bn_momentum, epsilon=config.bn_eps, rngs=rngs)
        self.fc1 = nnx.Linear(width, config.hidden, rngs=rngs)
        self.fc2 = nnx.Linear(config.hidden, config.hidden, rngs=rngs)
        self.out = nnx.Linear(config.hidden, 1, rngs=rngs)

    def __call__(self, image: jax.Array, lens_: Any = None) -> jax.Array:
        image = jnp.asarray(image)
        s, cin = self.config.image_size, self.config.in_chans
        if image.ndim != 4 or image.shape[1:] != (s, s, cin):
            raise ValueError(f"LensEstimator: image must be (B, {s}, {s}, {cin}), got {tuple(image.shape)}")
        gray = jnp.mean(image.astype(jnp.float32), axis=-1)
        feats = jax.lax.stop_gradient(jax.vmap(lambda g: lens_features(g, self.config))(gray))
        x = jax.nn.gelu(self.fc1(self.norm(feats)))
        x = jax.nn.gelu(self.fc2(x))
        return jax.nn.softplus(self.out(x)[:, 0])
