"""Checkpoints of a training run with orbax: every N steps and at the end, the last K kept, atomic, exact resume.

A checkpoint holds named pytrees of arrays ("items", e.g. "model": parameters, BatchNorm statistics and RNG keys;
"opt": the optimiser state) and one JSON document "meta" (step, data-loader position, configuration). Items restore
independently, so evaluation reads the model without the optimiser. Orbax writes each step into
``<dir>/<step>.orbax-checkpoint-tmp-*`` and renames it to ``<dir>/<step>`` only when complete, so a kill during a save
leaves the previous checkpoint the latest usable one (docs/performance.md#orbax-checkpoints).
"""

from __future__ import annotations

import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["Checkpointer", "latest_checkpoint_step"]


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree: Any) -> Any:
    """Typed PRNG keys → their uint32 key data (a plain array every orbax version stores)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _abstract(x: Any) -> Any:
    """The restore target of one leaf: shape, dtype and sharding of the template (so replicated state comes back
    replicated on the same devices)."""
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    if _is_key(x):
        x = jax.random.key_data(x)
    if isinstance(x, jax.Array):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
    x = np.asarray(x)
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def _from_storable(restored: Any, template: Any) -> Any:
    def back(r: Any, t: Any) -> Any:
        return jax.random.wrap_key_data(r, impl=jax.random.key_impl(t)) if _is_key(t) else r

    return jax.tree.map(back, restored, template)


class Checkpointer:
    """Saves and restores ({name: pytree}, JSON metadata) pairs under ``directory``, keeping the last ``max_to_keep``.

    ``save_every``: `maybe_save(step, ...)` saves when step % save_every == 0; `save(...)` always saves.
    Saves are synchronous: when `save` returns, the checkpoint is complete on disk (and the caller may donate or
    overwrite the arrays it passed).
    """

    def __init__(self, directory: str | pathlib.Path, *, max_to_keep: int = 3, save_every: int | None = None):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        if save_every is not None and save_every < 1:
            raise ValueError(f"save_every must be >= 1 or None, got {save_every}")
        self.directory = pathlib.Path(directory).resolve()
        self.save_every = save_every
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def all_steps(self) -> list[int]:
        """Steps of the complete checkpoints, ascending (partial ``*-tmp`` folders are never listed)."""
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, items: dict[str, Any], meta: dict[str, Any]) -> None:
        """Write the checkpoint of `step` (overwriting one of the same step) and prune to the last K.

        items: {name: pytree of arrays}; meta: a JSON-able dict."""
        if "meta" in items:
            raise ValueError("'meta' is reserved for the JSON metadata; rename that item")
        if step in self._manager.all_steps():
            self._manager.delete(step)
        args = {name: ocp.args.StandardSave(_to_storable(tree)) for name, tree in items.items()}
        self._manager.save(int(step), args=ocp.args.Composite(**args, meta=ocp.args.JsonSave(dict(meta))), force=True)
        self._manager.wait_until_finished()

    def maybe_save(self, step: int, items: dict[str, Any], meta: dict[str, Any]) -> bool:
        """Save when `step` is a multiple of save_every; returns whether it saved."""
        if self.save_every is None or step % self.save_every != 0:
            return False
        self.save(step, items, meta)
        return True

    def restore_meta(self, step: int | None = None) -> dict[str, Any]:
        """The JSON metadata of checkpoint `step` (default: the latest)."""
        step = self._resolve(step)
        restored = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(restored["meta"])

    def restore(self, templates: dict[str, Any], step: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Restore ({name: pytree}, meta) of checkpoint `step` (default: the latest), only the items named.

        `templates` maps item names to pytrees with the structure, shapes, dtypes and shardings of the saved ones
        (e.g. freshly initialised); a mismatch raises ValueError naming the checkpoint.
        """
        step = self._resolve(step)
        args = {name: ocp.args.StandardRestore(jax.tree.map(_abstract, t)) for name, t in templates.items()}
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(**args, meta=ocp.args.JsonRestore()))
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(
                f"checkpoint {self.directory / str(step)} does not match the model/optimiser being restored "
                f"(different config?): {err}"
            ) from err
        items = {name: _from_storable(restored[name], t) for name, t in templates.items()}
        return items, dict(restored["meta"])

    def _resolve(self, step: int | None) -> int:
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        if step is None:
            return steps[-1]
        if step not in steps:
            raise FileNotFoundError(f"no checkpoint of step {step} in {self.directory} (have {steps})")
        return step

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def latest_checkpoint_step(directory: str | pathlib.Path) -> int | None:
    """The latest complete checkpoint step under `directory`, or None (also when the folder does not exist)."""
    directory = pathlib.Path(directory)
    if not directory.is_dir():
        return None
    steps = [int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps) if steps else None
