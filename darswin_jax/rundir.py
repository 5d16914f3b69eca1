"""A run directory on disk: its configuration (run.json), its layout, its name. A leaf module that training, the
model directory I/O (`models.io`), evaluation and prediction all read.

Layout (written by `darswin_jax.train.loop.train`, or by `models.save_model` for converted weights):
    <workdir>/run.json          the RunConfig (model, config, overrides, ξ range, data, steps, ...)
    <workdir>/checkpoints/<step>/   orbax checkpoints (items "model", "opt"; JSON "meta")
    <workdir>/metrics.jsonl, metrics.csv   the training log (one row per logged step, validation δ1)
    <workdir>/eval/             evaluate.py's metrics.csv, metrics.json and plots
    <workdir>/.train.lock       locked by the one process training the run (`run_lock`)
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import time
from collections.abc import Iterator
from typing import Any

from darswin_jax._atomic import atomic_path
from darswin_jax._lock import file_lock, lock_holder
from darswin_jax._writable import check_writable
from darswin_jax.metrics import SILOG_LAMBDA

__all__ = [
    "LATEST",
    "LOCK_FILE",
    "RUNS_DIR",
    "RunConfig",
    "RunFolderBusy",
    "checkpoint_dir",
    "default_workdir",
    "load_run_config",
    "point_latest",
    "resolve_workdir",
    "run_lock",
    "train_state",
]

RUNS_DIR = pathlib.Path("runs")
LATEST = "latest"
LOCK_FILE = ".train.lock"


@dataclasses.dataclass
class RunConfig:
    """Everything that defines a training run; saved as <workdir>/run.json."""

    xi_range: tuple[float, float] | None  # None: trained on a lens family instead
    band: str | None = None  # the named ξ band, when the range came from one
    model: str = "darswin-unet"
    config: str = "tiny"
    overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    data: str | list[str] | None = None  # None: the built-in procedural scenes; a list: several fisheye folders
    steps: int = 300
    epochs: int | None = None  # when set, steps = epochs × batches per epoch (resolved when training starts)
    batch_size: int = 8
    seed: int = 0
    base_lr: float = 0.01
    optimizer: str = "sgd"  # "sgd" (published) or "adamw"
    warmup_steps: int = 0  # linear warm-up before the poly decay (0: the published schedule)
    weight_decay: float = 1e-4
    silog_lambda: float = SILOG_LAMBDA  # λ of the training loss (the published value; metrics always use it)
    checkpoint_every: int = 100
    keep: int = 3
    log_every: int = 10
    val_every: int = 100
    val_images: int = 16
    data_options: dict[str, Any] = dataclasses.field(default_factory=dict)  # open_source options
    lens_family: str | None = None  # a `data.LensFamily` text in place of the ξ range (docs/lenses.md#training)
    loader_options: dict[str, Any] = dataclasses.field(default_factory=dict)  # Loader / test_set render options
    init_from: str | None = None  # a pre-training run (pretrain.py) whose encoder initialises this model
    # Each `train.py --resume --extend-to N`: {"at_step": S, "steps": N}, the schedule refitted to N from step S.
    schedule_changes: list[dict[str, int]] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        if self.data is None and "style" not in self.data_options:  # run.json names the built-in scenes' style
            from darswin_jax.data.procedural import DEFAULT_STYLE

            self.data_options = {**self.data_options, "style": DEFAULT_STYLE}

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["xi_range"] = None if self.xi_range is None else list(self.xi_range)
        if not self.schedule_changes:  # a plain run's run.json (and cached pre-training name) as before
            del d["schedule_changes"]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunConfig:
        """The RunConfig of a run.json (keys it does not know are dropped; a removed option away from its old
        default is a ValueError)."""
        if d.get("encoder_lr_scale", 1.0) != 1.0:  # train.py --encoder-lr-scale, removed; 1.0 (off) is dropped below
            raise ValueError(
                f"this run.json sets encoder_lr_scale = {d['encoder_lr_scale']!r}: that option was removed; "
                "`git checkout a41ef73` has it"
            )
        known = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        if d.get("data") is None and "style" not in d.get("data_options", {}):
            # A run on built-in scenes from before their styles was trained on the classic generator.
            d["data_options"] = {**d.get("data_options", {}), "style": "classic"}
        d["xi_range"] = None if d.get("xi_range") is None else tuple(float(v) for v in d["xi_range"])
        return cls(**d)


def checkpoint_dir(workdir: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(workdir) / "checkpoints"


def resolve_workdir(workdir: str | os.PathLike | None) -> pathlib.Path:
    """The workdir given, or runs/latest; FileNotFoundError when it is not a training run."""
    path = pathlib.Path(workdir) if workdir is not None else RUNS_DIR / LATEST
    if not path.exists():
        hint = " (train one first: python train.py --xi-band medium)" if workdir is None else ""
        raise FileNotFoundError(f"workdir {path} does not exist{hint}")
    if not (path / "run.json").is_file():
        raise FileNotFoundError(f"{path} is not a training run: it has no run.json")
    return path.resolve()


def load_run_config(workdir: pathlib.Path) -> RunConfig:
    with open(workdir / "run.json") as f:
        return RunConfig.from_json(json.load(f))


class RunFolderBusy(RuntimeError):
    """Another process is training into the run folder (it holds its `run_lock`)."""


# The run folders this process holds locked, with their nesting depth: train.py locks its run before the pre-training
# and `train` locks it again, which must not wait for itself.
_HELD: dict[pathlib.Path, int] = {}


@contextlib.contextmanager
def run_lock(workdir: str | os.PathLike, *, enabled: bool = True) -> Iterator[None]:
    """Hold the run folder `workdir` (made if needed) as its one training process for the block: the lock file
    <workdir>/.train.lock, held with `flock`, dies with the process (no stale lock after a kill). RunFolderBusy,
    naming the folder and the holder's PID, when another process holds it; re-entrant within one process. Folders
    it made are removed again when the block leaves nothing in them but the lock.
    enabled=False (the other processes of a multi-host run, which train into process 0's folder): no lock."""
    path = pathlib.Path(os.path.abspath(workdir))
    if not enabled:
        yield
        return
    if path in _HELD:
        _HELD[path] += 1
        try:
            yield
        finally:
            _HELD[path] -= 1
        return
    check_writable(path, "--workdir")
    made = []  # the folders the lock makes, deepest first: removed again if the block leaves them empty
    probe = path
    while not probe.exists():
        made.append(probe)
        probe = probe.parent
    try:
        with file_lock(path / LOCK_FILE, blocking=False, record_pid=True) as held:
            if not held:
                pid = lock_holder(path / LOCK_FILE)
                who = f"process {pid}" if pid is not None else "another process"
                raise RunFolderBusy(
                    f"{path} is being trained by {who} (it holds {LOCK_FILE}): wait for it to finish or stop it"
                    + (f" (kill {pid})" if pid is not None else "")
                    + ", or train into another --workdir"
                )
            _HELD[path] = 1
            try:
                yield
            finally:
                del _HELD[path]
    finally:
        _remove_if_empty(made, path / LOCK_FILE)


def _remove_if_empty(folders: list[pathlib.Path], lock: pathlib.Path) -> None:
    """Remove `folders` (deepest first) that hold nothing but `lock`: a command that stopped before writing
    anything leaves no empty run folder behind."""
    if not folders:
        return
    with contextlib.suppress(OSError):
        if [p.name for p in folders[0].iterdir()] == [lock.name]:
            lock.unlink()
        for folder in folders:
            folder.rmdir()  # OSError (not empty): the run folder holds a run, or runs/ holds others


def train_state(workdir: pathlib.Path) -> str:
    """ "new" (nothing usable), "partial" (checkpoints short of the run's steps) or "done"."""
    from darswin_jax.checkpoint import latest_checkpoint_step  # orbax: only when asked

    if not (workdir / "run.json").is_file():
        return "new"
    step = latest_checkpoint_step(checkpoint_dir(workdir))
    if step is None:
        return "new"
    return "done" if step >= load_run_config(workdir).steps else "partial"


def default_workdir(
    model: str, band: str | None, xi_range: tuple[float, float] | None, lens_family: str | None = None
) -> pathlib.Path:
    """runs/<model>-<band>-<UTC time>, e.g. runs/darswin-unet-medium-20261212-171500 (the family's name, e.g.
    runs/darswin-unet-kb-..., for a lens-family run)."""
    if lens_family is not None:
        tag = lens_family.partition(":")[0]
    elif xi_range is None:  # a fisheye folder: each image's own camera
        tag = "cameras"
    else:
        tag = band if band else f"xi{xi_range[0]:g}-{xi_range[1]:g}"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    path = RUNS_DIR / f"{model}-{tag}-{stamp}"
    n = 1
    while path.exists():
        path = RUNS_DIR / f"{model}-{tag}-{stamp}-{n}"
        n += 1
    return path


def point_latest(workdir: pathlib.Path, *, name: str = LATEST) -> None:
    """Make <parent>/<name> (default latest) a relative symlink to `workdir` (atomically: a temporary link renamed
    over it)."""
    with atomic_path(workdir.parent / name) as tmp:
        tmp.symlink_to(workdir.name)
