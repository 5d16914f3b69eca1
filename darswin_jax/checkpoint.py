"""Checkpoints of a training run with orbax: every N steps and at the end, the last K kept, atomic, exact resume.

A checkpoint holds named pytrees of arrays ("items", e.g. "model": parameters, BatchNorm statistics and RNG keys;
"opt": the optimiser state) and one JSON document "meta" (step, data-loader position, configuration). Items restore
independently, so evaluation reads the model without the optimiser. Orbax writes each step into
``<dir>/<step>.orbax-checkpoint-tmp-*`` and renames it to ``<dir>/<step>`` only when complete, so a kill during a save
leaves the previous checkpoint the latest usable one (docs/performance.md#orbax-checkpoints).

Each complete step also holds SHA256SUMS, the checksum of every file of it (`sha256sum -c SHA256SUMS` in the step
folder checks it by hand). A restore checks the files it reads against it first, so a damaged step (bytes overwritten,
a file truncated or gone) is a `CheckpointDamaged` naming the step and the file, before orbax reads any of it; a step
without the file (saved before it existed) is read by orbax, whose read errors on damaged files become the same
`CheckpointDamaged`. `restore_newest_intact` falls back to the newest step that reads back whole.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import sys
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from darswin_jax._atomic import atomic_path

__all__ = ["MANIFEST", "CheckpointDamaged", "Checkpointer", "latest_checkpoint_step"]

MANIFEST = "SHA256SUMS"
# What orbax's (tensorstore's) errors say (lower case) when a step's files are damaged, measured on overwritten,
# truncated and removed files: the compressed data does not decode, a read runs past the end of a file, an index
# does not decode, a file is not there.
_DAMAGE_MARKERS = {
    "zstd": "its array data does not decode",
    "requested byte range": "a data file is shorter than its index says (truncated)",
    "data_loss": "an index file does not decode",
    "error decoding": "an index file does not decode",
    "not_found": "a file of it is missing",
}


class CheckpointDamaged(ValueError):
    """A checkpoint step whose files are damaged: `step`, and the `reason` (the file and what is wrong with it)."""

    def __init__(self, directory: pathlib.Path, step: int, reason: str):
        self.directory, self.step, self.reason = pathlib.Path(directory), int(step), reason
        super().__init__(f"checkpoint step {step} in {directory} is damaged: {reason}")


def _digest(path: pathlib.Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _write_manifest(step_dir: pathlib.Path) -> None:
    """<step_dir>/SHA256SUMS (sha256sum's format) of every file of the complete step."""
    files = sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST)
    lines = "".join(f"{_digest(p)}  {p.relative_to(step_dir).as_posix()}\n" for p in files)
    with atomic_path(step_dir / MANIFEST) as tmp:
        tmp.write_text(lines)


def _damage_reason(err: BaseException) -> str | None:
    """Why orbax could not read a step when its files are damaged, or None when the error says something else (the
    step does not fit the model being restored)."""
    chain, e = [], err
    while e is not None and e not in chain:
        chain.append(e)
        e = e.__cause__ or e.__context__
    if any(isinstance(e, (UnicodeDecodeError, json.JSONDecodeError)) for e in chain):
        return "a metadata file does not decode"
    text = " ".join(str(e) for e in chain).lower()
    return next((reason for marker, reason in _DAMAGE_MARKERS.items() if marker in text), None)


def _quiet_closed_loop() -> None:
    """Drop the "Event loop is closed" errors that tensorstore's pending reads raise, from its own threads and after
    the restore returned, once orbax gives up on a damaged step: hundreds of traceback lines that bury the one-line
    report. Every other unraisable error still reaches the previous hook."""
    previous = sys.unraisablehook
    if getattr(previous, "quiet_closed_loop", False):
        return

    def hook(unraisable: Any) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        previous(unraisable)

    hook.quiet_closed_loop = True
    sys.unraisablehook = hook


def _is_key(x: Any) -> bool:
    """A typed PRNG key array, or its abstract shape (`nnx.eval_shape`'s templates)."""
    return isinstance(x, (jax.Array, jax.ShapeDtypeStruct)) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree: Any) -> Any:
    """Typed PRNG keys → their uint32 key data (a plain array every orbax version stores)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, tree)


def _abstract(x: Any) -> Any:
    """The restore target of one leaf: shape, dtype and sharding of the template (so replicated state comes back
    replicated on the same devices)."""
    if isinstance(x, jax.ShapeDtypeStruct):
        if _is_key(x):
            data = jax.eval_shape(jax.random.key_data, x)
            return jax.ShapeDtypeStruct(data.shape, data.dtype, sharding=x.sharding)
        return x
    if _is_key(x):
        x = jax.random.key_data(x)
    if isinstance(x, jax.Array):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding)
    x = np.asarray(x)
    return jax.ShapeDtypeStruct(x.shape, x.dtype)


def _from_storable(restored: Any, template: Any) -> Any:
    def back(r: Any, t: Any) -> Any:
        return jax.random.wrap_key_data(r, dtype=t.dtype) if _is_key(t) else r

    return jax.tree.map(back, restored, template)


class Checkpointer:
    """Saves and restores ({name: pytree}, JSON metadata) pairs under ``directory``, keeping the last ``max_to_keep``.

    ``save_every``: `maybe_save(step, ...)` saves when step % save_every == 0; `save(...)` always saves.
    Saves are synchronous: when `save` returns, the checkpoint is complete on disk (and the caller may donate or
    overwrite the arrays it passed). read_only: only restores, and the folder is left as it is (a partial step another
    process is saving is not cleaned up).
    """

    def __init__(
        self,
        directory: str | pathlib.Path,
        *,
        max_to_keep: int = 3,
        save_every: int | None = None,
        read_only: bool = False,
    ):
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        if save_every is not None and save_every < 1:
            raise ValueError(f"save_every must be >= 1 or None, got {save_every}")
        self.directory = pathlib.Path(directory).resolve()
        self.save_every = save_every
        # A reader (evaluate.py, predict.py) of a run being trained must not remove the step it is saving.
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=not read_only,
            create=not read_only,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        self._verified: set[tuple[int, frozenset | None]] = set()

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
        self._verified = {key for key in self._verified if key[0] != int(step)}
        args = {name: ocp.args.StandardSave(_to_storable(tree)) for name, tree in items.items()}
        self._manager.save(int(step), args=ocp.args.Composite(**args, meta=ocp.args.JsonSave(dict(meta))), force=True)
        self._manager.wait_until_finished()
        if jax.process_index() == 0:  # the step is complete (renamed in place): its checksums
            _write_manifest(self.directory / str(int(step)))

    def maybe_save(self, step: int, items: dict[str, Any], meta: dict[str, Any]) -> bool:
        """Save when `step` is a multiple of save_every; returns whether it saved."""
        if self.save_every is None or step % self.save_every != 0:
            return False
        self.save(step, items, meta)
        return True

    def verify(self, step: int, items: Sequence[str] | None = None) -> bool:
        """Check step `step`'s files (only those of `items` and the step's own, when given) against its SHA256SUMS:
        CheckpointDamaged naming the first file that is missing or differs. → False when the step has no SHA256SUMS
        (nothing to check against), True when every file checked matches."""
        step_dir = self.directory / str(int(step))
        manifest = step_dir / MANIFEST
        if not manifest.is_file():
            return False
        key = (int(step), None if items is None else frozenset(items))
        if key in self._verified:  # each file is hashed once per Checkpointer
            return True
        try:
            entries = [line.split("  ", 1) for line in manifest.read_text().splitlines() if line.strip()]
        except (OSError, UnicodeDecodeError):
            entries = [["?"]]
        if not entries or any(len(e) != 2 or len(e[0]) != 64 for e in entries):
            raise CheckpointDamaged(self.directory, step, f"its {MANIFEST} does not read")
        for digest, rel in entries:
            if items is not None and "/" in rel and rel.split("/", 1)[0] not in items:
                continue
            path = step_dir / rel
            if not path.is_file():
                raise CheckpointDamaged(self.directory, step, f"{rel} is missing")
            if _digest(path) != digest:
                raise CheckpointDamaged(self.directory, step, f"{rel} differs from its checksum in {MANIFEST}")
        self._verified.add(key)
        return True

    def _orbax_restore(self, step: int, args: dict[str, Any]) -> Any:
        """orbax's restore of `args` (and "meta") from `step`, its checksums checked first; a read error on a damaged
        file is CheckpointDamaged, one that says the step does not fit the templates is ValueError."""
        if not self.verify(step, [*args, "meta"]):
            for name in args:  # without checksums: orbax takes a pytree item without its _METADATA for another tree
                item = self.directory / str(step) / name
                if item.is_dir() and not (item / "_METADATA").is_file():
                    raise CheckpointDamaged(self.directory, step, f"{name}/_METADATA is missing")
        try:
            return self._manager.restore(step, args=ocp.args.Composite(**args, meta=ocp.args.JsonRestore()))
        except Exception as err:
            reason = _damage_reason(err)
            if reason is not None:
                _quiet_closed_loop()
                raise CheckpointDamaged(self.directory, step, reason) from None
            if not isinstance(err, (ValueError, KeyError, TypeError)):
                raise
            raise ValueError(
                f"checkpoint {self.directory / str(step)} does not match the model/optimiser being restored "
                f"(different config?): {err}"
            ) from err

    def restore_meta(self, step: int | None = None) -> dict[str, Any]:
        """The JSON metadata of checkpoint `step` (default: the latest)."""
        return dict(self._orbax_restore(self.resolve(step), {})["meta"])

    def restore(self, templates: dict[str, Any], step: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Restore ({name: pytree}, meta) of checkpoint `step` (default: the latest), only the items named.

        `templates` maps item names to pytrees with the structure, shapes, dtypes and shardings of the saved ones
        (freshly initialised, or abstract: `nnx.eval_shape`); a mismatch raises ValueError naming the checkpoint.
        """
        step = self.resolve(step)
        args = {name: ocp.args.StandardRestore(jax.tree.map(_abstract, t)) for name, t in templates.items()}
        restored = self._orbax_restore(step, args)
        items = {name: _from_storable(restored[name], t) for name, t in templates.items()}
        return items, dict(restored["meta"])

    def restore_newest_intact(
        self, templates: dict[str, Any], *, announce: Callable[[str], None] = print
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """`restore` of the newest step that reads back whole: when newer ones are damaged, one line through
        `announce` names them and the step used. CheckpointDamaged (of the newest) when every step is damaged."""
        damaged: list[CheckpointDamaged] = []
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        for step in reversed(steps):
            try:
                out = self.restore(templates, step)
            except CheckpointDamaged as err:
                damaged.append(err)
                continue
            if damaged:
                names = ", ".join(str(d.step) for d in damaged)
                verb = "is" if len(damaged) == 1 else "are"
                announce(
                    f"warning: checkpoint step{'s' * (len(damaged) > 1)} {names} in {self.directory} {verb} damaged "
                    f"({damaged[0].reason}); using step {step}, the newest intact one"
                )
            return out
        if len(damaged) == 1:
            raise damaged[0]
        older = ", ".join(str(d.step) for d in reversed(damaged[1:]))
        raise CheckpointDamaged(self.directory, damaged[0].step, f"{damaged[0].reason}; so are the older steps {older}")

    def resolve(self, step: int | None) -> int:
        """`step`, or the latest when None; FileNotFoundError when there is no such checkpoint."""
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
