"""The compiled eval-mode forward of a model on a device mesh, shared by the training loop (validation),
evaluation, prediction and the experiments; none of them needs the training loop itself.

The prediction is a pure function of (params, rest, image, ξ) after `nnx.split`, jitted with a hashable
`ModelSpec` as its static part. Images are sharded over a 1-D 'data' mesh, the model state is replicated, and the
k-NN tables are computed inside the compiled function from ξ.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from darswin_jax import backend
from darswin_jax._memory import release_unused_memory
from darswin_jax._progress import Progress
from darswin_jax.lens import RadialLens, stack_lenses
from darswin_jax.metrics import depth_metrics, evaluation_metrics, mean_metrics
from darswin_jax.models.io import knn_tables

__all__ = ["BATCH_KEYS", "ModelSpec", "Predictor", "data_mesh", "evaluate_batches", "evaluate_test_set", "forward"]

BATCH_KEYS = ("image", "depth", "mask", "xi")
# `release_memory=None` releases memory for models at least this large (docs/performance.md#memory-release).
RELEASE_MEMORY_MIN_BYTES = 64 * 2**20


def data_mesh(devices: list[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh named 'data' over `devices` (default: every device of every process)."""
    devices = list(jax.devices() if devices is None else devices)
    return jax.make_mesh((len(devices),), ("data",), axis_types=(AxisType.Auto,), devices=devices)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """The static part of the compiled prediction (hashable): equal specs share one compilation in a process."""

    graphdef: nnx.GraphDef
    eval_graphdef: nnx.GraphDef
    model_name: str
    model_config: Any
    mesh: jax.sharding.Mesh


def forward(spec: ModelSpec, graphdef: nnx.GraphDef, params: Any, rest: Any, image: jax.Array, lens):
    """The merged model and its prediction for (image, ξ); k-NN tables from ξ. → (model, pred)."""
    # copy=True: the variables merged here belong to this trace, so BatchNorm may update them under grad.
    model = nnx.merge(graphdef, params, rest, copy=True)
    table = knn_tables(spec.model_name, spec.model_config, lens)
    if table is not None and table.shape[0] != image.shape[0]:  # one lens without parameters for the whole batch
        table = jnp.broadcast_to(table, (image.shape[0], *table.shape[1:]))
    pred = model(image, lens, table) if table is not None else model(image, lens)
    return model, pred


@functools.partial(jax.jit, static_argnames="spec")
def _predict(params: Any, rest: Any, image: jax.Array, lens, *, spec: ModelSpec) -> jax.Array:
    with backend.use(backend.mesh_platform(spec.mesh)):  # the formulations of the platform it runs on
        pred = forward(spec, spec.eval_graphdef, params, rest, image, lens)[1]
    return jax.lax.with_sharding_constraint(pred, NamedSharding(spec.mesh, P("data")))


class Predictor:
    """A model's state (params, rest) replicated on a mesh and its compiled eval-mode prediction.

    `rest` is every non-parameter variable (BatchNorm statistics, the dropout RNG key and count). `predict` runs
    eval mode in chunks of `predict_batch` (rounded up to a multiple of the device count).

    release_memory: whether to hand freed heap back to the OS (`malloc_trim`) and drop JAX's compiled-function
    caches after building the state (and, in a `Trainer`, after compiling and after creating the optimiser state).
    Both are process-wide. None (default): only for a model whose parameters take >= 64 MiB, where they were
    measured to cut the peak memory (docs/performance.md#memory-release); True / False: always / never.
    """

    def __init__(
        self,
        model: nnx.Module,
        model_name: str,
        model_config: Any,
        *,
        mesh: jax.sharding.Mesh | None = None,
        predict_batch: int = 8,
        release_memory: bool | None = None,
    ):
        mesh = mesh if mesh is not None else data_mesh()
        self.mesh = mesh
        self.replicated = NamedSharding(mesh, P())
        self.batch_sharding = NamedSharding(mesh, P("data"))
        model.eval()
        eval_graphdef = nnx.split(model, nnx.Param, ...)[0]
        model.train()
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)
        self.model_spec = ModelSpec(graphdef, eval_graphdef, model_name, model_config, mesh)
        n = mesh.devices.size
        self.predict_batch = -(-predict_batch // n) * n  # a multiple of the device count
        self.params, self.rest = jax.device_put((params, rest), self.replicated)
        if release_memory is None:
            release_memory = sum(x.nbytes for x in jax.tree.leaves(self.params)) >= RELEASE_MEMORY_MIN_BYTES
        self.release_memory = bool(release_memory)
        if self.release_memory:  # the eager initialisation's temporaries and its cached small programs
            release_unused_memory(clear_jax_caches=True)

    def shard(self, batch: dict[str, np.ndarray], keys: tuple[str, ...] = BATCH_KEYS) -> dict[str, jax.Array]:
        """This process's part of a batch (numpy) → global arrays sharded over the 'data' axis (a lens batch
        field by field)."""
        n = self.mesh.devices.size // jax.process_count()
        b = len(batch[keys[0]])
        if b % n:
            raise ValueError(f"the per-process batch size {b} must be a multiple of the local device count {n}")

        def put(v):
            return jax.make_array_from_process_local_data(self.batch_sharding, np.asarray(v))

        return {k: jax.tree.map(put, batch[k]) for k in keys}

    def predict(self, image: np.ndarray, lens) -> np.ndarray:
        """(B, H, W, 3) normalised images, (B,) ξ or a `lens.RadialLens` batch of that shape (or one lens without
        parameters, for every image) → (B, H, W) depth in metres, eval mode (one compilation for every B and lens
        family: the images go through in chunks of predict_batch, the last one padded)."""
        image = np.asarray(image, np.float32)
        # A lens batch is a pytree of (B,) parameter arrays: each leaf is chunked, padded and sharded like ξ.
        leaves, tree = jax.tree.flatten(lens if isinstance(lens, RadialLens) else np.asarray(lens, np.float32))
        leaves = [np.asarray(v, np.float32) for v in leaves]
        if any(v.shape != image.shape[:1] for v in leaves):
            raise ValueError(
                f"predict: the lens must have shape ({len(image)},) (ξ values or a lens batch of that shape)"
            )
        out = []
        for i in range(0, len(image), self.predict_batch):
            im, xs = image[i : i + self.predict_batch], [v[i : i + self.predict_batch] for v in leaves]
            pad = self.predict_batch - len(im)
            if pad:
                im = np.concatenate([im, np.repeat(im[-1:], pad, 0)])
                xs = [np.concatenate([v, np.repeat(v[-1:], pad, 0)]) for v in xs]
            sharded = self.shard({"image": im}, keys=("image",))["image"]
            curve = jax.tree.unflatten(tree, [self.shard({"xi": v}, keys=("xi",))["xi"] for v in xs])
            pred = _predict(self.params, self.rest, sharded, curve, spec=self.model_spec)
            out.append(np.asarray(jax.device_get(pred))[: len(im) - pad])
        return np.concatenate(out)

    def num_params(self) -> int:
        return int(sum(x.size for x in jax.tree.leaves(self.params)))


def evaluate_batches(
    predictor: Predictor,
    batches: list[dict[str, np.ndarray]],
    *,
    progress: Progress | None = None,
    median: bool = True,
) -> dict[str, float]:
    """Mean depth metrics of the predictor's model (eval mode) over `batches` (docs/reference.md#evaluation): as
    measured (METRIC_NAMES) and, with `median` (default), median-scaled per image too (MEDIAN_METRIC_NAMES,
    `metrics.evaluation_metrics`); the training loop's validation, which logs δ1 and AbsRel only, skips those.

    A batch with a "tilt" (B, 2) of camera pitch and roll (degrees; `darswin_jax.level`) is levelled first: each
    image is resampled to the level view, predicted there, and its depth mapped back; pixels whose ray leaves the
    level view are left out of the scores, and the result's "level_coverage" is the fraction of valid pixels kept.
    """
    per_image: dict[str, list[np.ndarray]] = {}
    kept, valid = 0, 0
    for batch in batches:
        curve = batch["xi"]  # ξ (B,), or a lens batch / one lens without parameters (Predictor.predict)
        curve = curve if isinstance(curve, RadialLens) else np.asarray(curve, np.float32)
        image, mask = np.asarray(batch["image"]), np.asarray(batch["mask"])
        if "tilt" in batch:
            image, back = _levelled(image, curve, np.asarray(batch["tilt"], np.float64))
            pred, covered = back(predictor.predict(image, curve))
            kept, valid = kept + int((mask & covered).sum()), valid + int(mask.sum())
            mask = mask & covered
        else:
            pred = predictor.predict(image, curve)
        metrics = evaluation_metrics if median else depth_metrics
        m = metrics(pred, np.asarray(batch["depth"]), mask)
        for k, v in m.items():
            per_image.setdefault(k, []).append(np.asarray(v))
        if progress is not None:
            progress.update(len(batch["image"]))
    out = mean_metrics({k: np.concatenate(v) for k, v in per_image.items()})
    if valid:
        out["level_coverage"] = kept / valid
    return out


def _levelled(images: np.ndarray, curve, tilts: np.ndarray):
    """(the level views of `images` through their lenses, back: level-view depth (B, S, S) → (the images' own
    depth, covered))."""
    from darswin_jax import level
    from darswin_jax.data.common import normalize_rgb
    from darswin_jax.lens import unstack_lenses

    if tilts.shape != (len(images), 2):
        raise ValueError(f"tilt must be (B, 2) pitch and roll per image, got shape {tilts.shape}")
    lenses = unstack_lenses(curve) if isinstance(curve, RadialLens) else [float(x) for x in curve]
    if len(lenses) == 1:  # a lens without parameters serves every image
        lenses *= len(images)
    black = normalize_rgb(np.zeros(3))  # the images are normalised: the crescent without a source is black
    views = np.stack(
        [level.level_image(im, c, *t, fill=black)[0] for im, c, t in zip(images, lenses, tilts, strict=True)]
    )

    def back(depth) -> tuple[np.ndarray, np.ndarray]:
        pairs = [level.level_depth_back(d, c, *t) for d, c, t in zip(np.asarray(depth), lenses, tilts, strict=True)]
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    return views, back


def evaluate_test_set(
    predictor: Predictor,
    test: dict[str, np.ndarray],
    *,
    batch_size: int = 8,
    num_images: int | None = None,
    curve: RadialLens | None = None,
    tilts: np.ndarray | None = None,
) -> dict[str, float]:
    """`evaluate_batches` over the first `num_images` (default all) of a fixed-lens test set (`data.test_set`): a
    ξ set carries its "xi"; the set of another lens family does not, and `curve` is then every image's lens.
    tilts: (N, 2) each image's camera pitch and roll, to level the images by (`evaluate_batches`)."""
    n = len(test["image"]) if num_images is None else min(num_images, len(test["image"]))
    if "xi" not in test and curve is None:
        raise ValueError("evaluate_test_set: a test set without 'xi' needs its lens (curve=...)")
    batches = []
    for i in range(0, n, batch_size):
        end = min(i + batch_size, n)  # the first n images, not n rounded up to a batch
        batch = {k: np.asarray(test[k][i:end]) for k in ("image", "depth", "mask")}
        batch["xi"] = np.asarray(test["xi"][i:end]) if "xi" in test else stack_lenses([curve] * (end - i))
        if tilts is not None:
            batch["tilt"] = np.asarray(tilts)[i:end]
        batches.append(batch)
    return evaluate_batches(predictor, batches)
