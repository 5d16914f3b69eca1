"""The loader: panoramas → fisheye batches, deterministic, exactly resumable, prefetched on threads.

Batch b of epoch e holds positions b·B .. b·B + B − 1 of that epoch's order (a seeded permutation of the split
when shuffling). Every random choice of a sample (ξ, yaw, augmentation) comes from a generator seeded by
(seed, epoch, position), so the batches do not depend on thread timing, and resuming from `get_state()`
replays exactly the batches an uninterrupted run would have produced.
"""

from __future__ import annotations

import concurrent.futures
import math
import queue
import threading
import weakref
from typing import Any

import numpy as np

from darswin_jax import lens
from darswin_jax.data.augment import AUGMENTATIONS, augment_sample
from darswin_jax.data.bands import LensFamily, LensMixture, draw_xi, lens_distribution, resolve_xi_range
from darswin_jax.data.common import MAX_DEPTH, normalize_rgb
from darswin_jax.data.fisheye import fisheye_from_panorama, fov_mask

__all__ = ["Loader", "XI_MODES", "render_sample"]

XI_MODES = ("sample", "panorama")
_STATE_VERSION = 1
# Salts that keep the per-sample and per-panorama random streams apart.
_SALT_SAMPLE, _SALT_PANORAMA, _SALT_ORDER = 1, 2, 3


def render_sample(
    source,
    index: int,
    xi: float | lens.RadialLens,
    *,
    yaw_deg: float = 0.0,
    rng: np.random.Generator | None = None,
    augment: str = "none",
    size: int = 64,
    render_size: int = 512,
    fov_deg: float = lens.DEFAULT_FOV_DEG,
    max_depth: float = MAX_DEPTH,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One fisheye of panorama `index` through ξ or one lens: rgb (S, S, 3) in [0, 1], depth (S, S) m, mask (S, S)
    bool."""
    rgb, depth = source.load(int(index))
    try:
        fish = fisheye_from_panorama(
            rgb,
            depth,
            xi,
            yaw_deg=yaw_deg,
            fov_deg=fov_deg,
            size=size,
            render_size=render_size,
            max_depth=max_depth,
        )
    except ValueError as err:
        name = source.names[int(index)] if hasattr(source, "names") else index
        raise ValueError(f"panorama {name}: {err}") from err
    if augment != "none":
        if rng is None:
            raise ValueError("augmentation needs a random generator")
        fish = augment_sample(
            rng, fish[0], fish[1], mode=augment, inside=fov_mask(size, render_size), curve=xi, fov_deg=fov_deg
        )
    return fish


class Loader:
    """Iterator of fisheye batches from a panorama source (see `open_source`).

    Each batch is a dict of numpy arrays: image (B, S, S, 3) float32 normalised with the published RGB
    statistics, depth (B, S, S) float32 metres (0 where invalid), mask (B, S, S) bool, xi (B,) float32 (with a
    lens_family: the batch's lenses, a lens batch of that family with fields (B,) float32, or the one lens of a
    family without parameters), and label (B,) int32 when the source is a classification source (`data.classes`).

    Options: split "train" | "test" | "all"; xi_range (lo, hi) or a band name (or band=); xi_mode "sample" (ξ
    drawn for every sample, the paper) or "panorama" (once per panorama, the published code); lens_family (a
    `bands.LensFamily` or its text, such as "kb:-0.02..0.02,0,0,0", in place of a ξ range: each sample's lens is
    drawn from it as ξ would be; a `bands.LensMixture` or its `mix:` text draws from several families, and xi is then
    each sample's equivalent unified ξ (B,) float32, `lens_fit.equivalent_xi`); random_yaw
    (uniform in [0°, 360°), default on for train); augment "none" | "flip" | "published" | "flip-crescent" |
    "flip-noise" (`data.augment`; default "published" for train); shuffle (default on for train); drop_last
    (default True); epochs (None = endless); size / render_size / fov_deg of the fisheye; prefetch (batches queued
    ahead), workers (threads rendering samples); shard (index, count) for data-parallel processes: every process
    gives the same seed and takes its batch_size slice of each global batch of count · batch_size (the slices
    together are exactly the batch of an unsharded loader with that batch size).
    """

    def __init__(
        self,
        source,
        *,
        split: str = "train",
        batch_size: int = 8,
        xi_range: tuple[float, float] | str | None = None,
        band: str | None = None,
        seed: int = 0,
        xi_mode: str = "sample",
        random_yaw: bool | None = None,
        augment: str | None = None,
        shuffle: bool | None = None,
        drop_last: bool = True,
        epochs: int | None = None,
        size: int = 64,
        render_size: int = 512,
        fov_deg: float = lens.DEFAULT_FOV_DEG,
        max_depth: float = MAX_DEPTH,
        prefetch: int = 4,
        workers: int = 2,
        shard: tuple[int, int] = (0, 1),
        lens_family: LensFamily | LensMixture | str | None = None,
    ):
        if isinstance(xi_range, str):
            band, xi_range = xi_range, None
        self.native = bool(getattr(source, "native", False))
        if self.native:  # a fisheye folder: each image comes through its own camera, with its own lens
            if band is not None or xi_range is not None or lens_family is not None:
                raise ValueError(
                    "a fisheye folder's images come through their own cameras: give no ξ band, range or lens family"
                )
            self.lens_family, self.xi_range = None, None
        elif lens_family is not None:
            if band is not None or xi_range is not None:
                raise ValueError("give either a lens_family or a ξ band / xi_range, not both")
            family = lens_family
            if not isinstance(family, (LensFamily, LensMixture)):
                family = lens_distribution(family)
            family.check(fov_deg)
            self.lens_family, self.xi_range = family, None
        else:
            self.lens_family, self.xi_range = None, resolve_xi_range(band, xi_range)
        if not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        if xi_mode not in XI_MODES:
            raise ValueError(f"xi_mode must be one of {XI_MODES}, got {xi_mode!r}")
        train = split == "train"
        augment = ("published" if train else "none") if augment is None else augment
        if augment not in AUGMENTATIONS:
            raise ValueError(f"augment must be one of {AUGMENTATIONS}, got {augment!r}")
        if augment == "flip-crescent" and self.native:
            raise ValueError("augment flip-crescent: a fisheye folder's images are not rendered level; use flip")
        if augment == "flip-noise" and self.native:
            raise ValueError("augment flip-noise: a fisheye folder's photos carry their camera's own noise; use flip")
        if epochs is not None and (not isinstance(epochs, (int, np.integer)) or epochs < 1):
            raise ValueError(f"epochs must be None (endless) or a positive integer, got {epochs!r}")
        if prefetch < 1 or workers < 1:
            raise ValueError(f"prefetch and workers must be >= 1, got {prefetch} and {workers}")
        self.source = source
        self.split = split
        self.indices = source.split_indices(split)
        self.batch_size = int(batch_size)
        try:
            shard_index, shard_count = (int(v) for v in shard)
        except (TypeError, ValueError):
            raise ValueError(f"shard must be a pair (index, count), got {shard!r}") from None
        if shard_count < 1 or not 0 <= shard_index < shard_count:
            raise ValueError(f"shard must satisfy 0 <= index < count, got {shard!r}")
        self.shard = (shard_index, shard_count)
        self.seed = int(seed)
        self.xi_mode = xi_mode
        self.random_yaw = train if random_yaw is None else bool(random_yaw)
        self.augment = augment
        self.shuffle = train if shuffle is None else bool(shuffle)
        self.drop_last = bool(drop_last)
        self.epochs = epochs
        self.render = dict(
            size=int(size), render_size=int(render_size), fov_deg=float(fov_deg), max_depth=float(max_depth)
        )
        n = len(self.indices)
        global_batch = self.batch_size * shard_count
        self._groups = self._lens_groups() if self.native else None
        if self._groups is not None and len(self._groups) > 1:
            # A batch holds one lens family (its lenses stack into one batch): whole batches of each family.
            if not self.drop_last:
                raise ValueError(
                    f"split {split!r} mixes lens families ({', '.join(self._groups)}): batches of one family need "
                    "drop_last=True (evaluation groups the images by camera itself: data.native_batches)"
                )
            self.steps_per_epoch = sum(len(g) // global_batch for g in self._groups.values())
        else:
            self.steps_per_epoch = n // global_batch if self.drop_last else math.ceil(n / global_batch)
        if self.steps_per_epoch == 0 and self._groups is not None and len(self._groups) > 1:
            sizes = ", ".join(f"{k}: {len(v)}" for k, v in self._groups.items())
            raise ValueError(
                f"split {split!r} has no lens family with a whole batch of {global_batch} images ({sizes}): a batch "
                "holds one family; use a smaller batch size"
            )
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"split {split!r} has {n} panoramas, fewer than one batch of {global_batch} (drop_last=True)"
            )
        self._prefetch = int(prefetch)
        self._workers = int(workers)
        self._epoch, self._batch = 0, 0  # position of the next batch handed out
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue | None = None
        self._stop: threading.Event | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None

    # --- the deterministic plan -----------------------------------------------------------------------------
    def __len__(self) -> int:
        """Batches per epoch."""
        return self.steps_per_epoch

    def _lens_groups(self) -> dict[str, np.ndarray]:
        """A native source's split indices by lens family."""
        groups: dict[str, list[int]] = {}
        for i in self.indices:
            groups.setdefault(self.source.lens_group(int(i)), []).append(int(i))
        return {k: np.asarray(v) for k, v in sorted(groups.items())}

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Panorama indices of `epoch` in visiting order (for a native source of several lens families: whole
        global batches of one family each, the families' batches interleaved in a seeded order)."""
        rng = np.random.default_rng([self.seed, _SALT_ORDER, epoch])
        if self._groups is not None and len(self._groups) > 1:
            global_batch = self.batch_size * self.shard[1]
            blocks = []
            for members in self._groups.values():
                members = rng.permutation(members) if self.shuffle else members
                whole = len(members) // global_batch * global_batch
                blocks += list(members[:whole].reshape(-1, global_batch))
            order = rng.permutation(len(blocks)) if self.shuffle else np.arange(len(blocks))
            return np.concatenate([blocks[b] for b in order]) if blocks else np.zeros(0, np.int64)
        if not self.shuffle:
            return self.indices
        return rng.permutation(self.indices)

    def _draw(self, rng: np.random.Generator):
        """One sample's lens: ξ (float32-exact) from the band, or a lens of the family."""
        if self.lens_family is not None:
            return self.lens_family.draw(rng)
        return float(np.float32(draw_xi(rng, self.xi_range)))  # the batch reports float32; render exactly that

    def _panorama_xi(self, index: int):
        return self._draw(np.random.default_rng([self.seed, _SALT_PANORAMA, int(index)]))

    def make_batch(self, epoch: int, batch: int, pool: concurrent.futures.Executor | None = None) -> dict[str, Any]:
        """Batch `batch` of epoch `epoch` (pure function of the loader's settings; what iteration yields)."""
        order = self.epoch_order(epoch)
        # Shard i of n takes its slice of the global batch; the per-sample seeds use the global position, so
        # the shards of a batch together are exactly the unsharded loader's batch of n · batch_size.
        index, count = self.shard
        first = (batch * count + index) * self.batch_size
        positions = range(first, min(first + self.batch_size, len(order)))
        jobs = [self._sample_job(epoch, p, int(order[p])) for p in positions]
        results = list(pool.map(lambda job: job(), jobs)) if pool is not None else [job() for job in jobs]
        rgb = np.stack([r[0] for r in results])
        out = {
            "image": normalize_rgb(rgb),
            "depth": np.stack([r[1] for r in results]).astype(np.float32),
            "mask": np.stack([r[2] for r in results]),
            "xi": self._stack_lenses([r[3] for r in results]),
        }
        labels = getattr(self.source, "labels", None)  # a classification source (`data.classes`)
        if labels is not None:
            out["label"] = np.asarray([labels[int(order[p])] for p in positions], dtype=np.int32)
        return out

    def _stack_lenses(self, lenses: list):
        if self.native:
            return lens.stack_lenses(lenses)
        if self.lens_family is None:
            return np.array(lenses, dtype=np.float32)
        if isinstance(self.lens_family, LensMixture):  # families that do not stack: their equivalent unified ξ
            from darswin_jax.lens_fit import equivalent_xi

            return equivalent_xi(lenses, self.render["fov_deg"]).astype(np.float32)
        return lens.stack_lenses(lenses)

    def _native_job(self, rng: np.random.Generator, index: int):
        """A fisheye-folder sample: its camera's view, augmented by turning it about the optical axis and mirroring
        it in the render itself (exact: the lens is radially symmetric), as the published scheme does on pixels."""
        roll, flip = 0.0, False
        if self.augment == "flip":
            flip = bool(rng.random() < 0.5)
        elif self.augment == "published":
            p = rng.random()
            if p < 0.5:  # rot90 by k, then a flip along a random axis (along rows: a mirror turned by 180°)
                k, axis = int(rng.integers(0, 4)), int(rng.integers(0, 2))
                roll, flip = 90.0 * k + (180.0 if axis == 0 else 0.0), True
            elif p < 0.75:
                roll = float(rng.integers(-20, 20))
        options = {k: v for k, v in self.render.items() if k != "render_size"}

        def job():
            return self.source.sample(index, roll_deg=roll, flip=flip, **options)

        return job

    def _sample_job(self, epoch: int, position: int, index: int):
        rng = np.random.default_rng([self.seed, _SALT_SAMPLE, epoch, position])
        if self.native:
            return self._native_job(rng, index)
        xi = self._draw(rng) if self.xi_mode == "sample" else self._panorama_xi(index)
        yaw = float(rng.uniform(0.0, 360.0)) if self.random_yaw else 0.0

        def job():
            out = render_sample(self.source, index, xi, yaw_deg=yaw, rng=rng, augment=self.augment, **self.render)
            return out + (xi,)

        return job

    # --- state ----------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """JSON-able position of the next batch (plus the settings it is only valid with)."""
        return {
            "version": _STATE_VERSION,
            "epoch": self._epoch,
            "batch": self._batch,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "shard": list(self.shard),
            "split": self.split,
            "source": getattr(self.source, "key", None),
            "xi_range": None if self.xi_range is None else list(self.xi_range),
            "lens_family": None if self.lens_family is None else self.lens_family.spec(),
            "xi_mode": self.xi_mode,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Resume at a position from `get_state()`; ValueError when it was saved with other settings."""
        try:
            epoch, batch = int(state["epoch"]), int(state["batch"])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"not a Loader state (needs integer 'epoch' and 'batch'): {state!r}") from None
        mine = self.get_state()
        for key in ("version", "seed", "batch_size", "split", "source", "xi_range", "lens_family", "xi_mode", "shard"):
            if key in state and list(np.atleast_1d(state[key])) != list(np.atleast_1d(mine[key])):
                raise ValueError(
                    f"Loader state was saved with {key}={state[key]!r}, this loader has {key}={mine[key]!r}; "
                    "resuming would not replay the same batches"
                )
        if epoch < 0 or not 0 <= batch <= self.steps_per_epoch:
            raise ValueError(f"Loader state position out of range: epoch {epoch}, batch {batch}")
        self._shutdown()
        self._epoch, self._batch = epoch, batch
        self._normalise_position()

    def _normalise_position(self) -> None:
        if self._batch >= self.steps_per_epoch:
            self._epoch, self._batch = self._epoch + 1, 0

    # --- iteration with a prefetch thread -------------------------------------------------------------------
    def __iter__(self):
        return self

    def __next__(self) -> dict[str, Any]:
        if self.epochs is not None and self._epoch >= self.epochs:
            raise StopIteration
        if self._thread is None:
            self._start()
        item = self._queue.get()
        if isinstance(item, BaseException):
            self._shutdown()
            raise item
        epoch, batch, data = item
        assert (epoch, batch) == (self._epoch, self._batch), "prefetch out of order"
        self._batch += 1
        self._normalise_position()
        return data

    def _start(self) -> None:
        self._queue = queue.Queue(maxsize=self._prefetch)
        self._stop = threading.Event()
        self._pool = concurrent.futures.ThreadPoolExecutor(self._workers, thread_name_prefix="darswin-data")
        start = (self._epoch, self._batch)
        # The thread holds only a weak reference, so a loader dropped without close() is collected and its
        # thread ends.
        self._thread = threading.Thread(
            target=Loader._produce,
            args=(weakref.ref(self), start, self._queue, self._stop, self._pool),
            daemon=True,
            name="darswin-prefetch",
        )
        self._thread.start()

    @staticmethod
    def _produce(ref, start, out: queue.Queue, stop: threading.Event, pool) -> None:
        def put(item) -> bool:
            while not stop.is_set():
                if ref() is None:
                    return False
                try:
                    out.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        epoch, batch = start
        try:
            while not stop.is_set():
                loader = ref()
                if loader is None or (loader.epochs is not None and epoch >= loader.epochs):
                    return
                item = (epoch, batch, loader.make_batch(epoch, batch, pool))
                steps = loader.steps_per_epoch
                del loader
                if not put(item):
                    return
                batch += 1
                if batch >= steps:
                    epoch, batch = epoch + 1, 0
        except BaseException as err:  # handed to the consumer, which re-raises it
            put(err)

    def _shutdown(self) -> None:
        if self._thread is not None:
            self._stop.set()
            if threading.current_thread() is not self._thread:  # __del__ may run on the producer thread
                self._thread.join()
            self._pool.shutdown(wait=False)
        self._thread = self._queue = self._stop = self._pool = None

    def close(self) -> None:
        """Stop the prefetch thread (iteration can restart later from the current position)."""
        self._shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self._shutdown()
        except Exception:  # interpreter shutdown
            pass
