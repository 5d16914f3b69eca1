"""Test set-up shared by all modules: the package on the path, golden data location, one compilation cache and one
data cache per session."""

import atexit
import collections
import os
import pathlib
import shutil
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# One XLA compilation cache for this test session, fresh each run and removed at its end by the process that made
# it: the many tests that build the same small model compile it once (JAX reads these variables at import;
# subprocesses and pytest-xdist workers inherit them).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="darswin-test-xla-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
# The package's data cache (scenes, test sets, floors, pre-trainings): a fresh one per session, never the user's
# ~/.cache/darswin_jax or $DARSWIN_CACHE, so that no test reads what an earlier run left there or writes into it.
if not os.environ.get("DARSWIN_TEST_CACHE_SET"):
    os.environ["DARSWIN_TEST_CACHE_SET"] = "1"
    os.environ["DARSWIN_CACHE"] = tempfile.mkdtemp(prefix="darswin-test-cache-")
    atexit.register(shutil.rmtree, os.environ["DARSWIN_CACHE"], ignore_errors=True)
# Cheap compiles (XLA_FLAGS, which subprocesses and xdist workers inherit): the suite compiles a few hundred small
# programs and runs each a few steps, so XLA:CPU's LLVM optimisation is most of its time
# (docs/performance.md#test-suite). Lowering LLVM's effort keeps XLA's code generator; the bit-exact tests (native
# kernel against XLA, resumes) pass under it. The learning test, which runs 100 steps, opts out (the
# `full_optimisation_env` fixture, then level 1); DARSWIN_TEST_FAST_COMPILE=0, or a --xla_backend_optimization_level
# of one's own, runs the suite with XLA's defaults.
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
if os.environ.get("DARSWIN_TEST_FAST_COMPILE", "1") != "0" and "xla_backend_optimization_level" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = " ".join([*os.environ.get("XLA_FLAGS", "").split(), *FAST_COMPILE_FLAGS])


# Every program, however quick to compile: a model's eager initialisation compiles one small program per parameter
# shape, which the other worker and the subprocesses then read back instead of compiling.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import pytest  # noqa: E402

# The authors' reference values, part of the repository (tests/golden/README.md says how each was made).
GOLDEN = pathlib.Path(__file__).resolve().parent / "golden"


# Modules holding the suite's longest tests (a subprocess training, the GPU check's CPU run): scheduled first, so that
# no worker starts one of them while the other has nothing left to do; then the modules with the most tests, as
# pytest-xdist's --dist loadscope orders them by itself. Its own reordering would undo this (it sent these two
# modules, which have few tests, last), so it is turned off.
LONG_FIRST = ("test_train_loop.py", "test_benchmarks_gpu_check.py")


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist >= 3.6
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    count = collections.Counter(item.path for item in items)
    # Stable, and each module's tests are contiguous: modules move as wholes.
    items.sort(key=lambda item: (item.path.name not in LONG_FIRST, -count[item.path]))


@pytest.fixture(scope="session")
def golden_dir() -> pathlib.Path:
    return GOLDEN


@pytest.fixture(scope="session")
def golden(golden_dir):
    """tests/golden/model_small.npz: the published model's small config, its weights, inputs and intermediates."""
    import numpy as np

    with np.load(golden_dir / "model_small.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="session")
def lm(golden_dir):
    """tests/golden/loss_metrics.npz, its pred, target and mask as (B, H, W) arrays (stored NCHW with C = 1)."""
    import numpy as np

    with np.load(golden_dir / "loss_metrics.npz") as z:
        out = {k: z[k] for k in z.files}
    for k in ("pred", "target", "mask"):
        out[k] = out[k][:, 0]
    return out


@pytest.fixture(scope="session")
def as_layout():
    """(B, H, W) → itself ("bhw") or (B, H, W, 1) ("bhw1"): the two input layouts the loss and metrics accept."""
    return lambda x, layout: x if layout == "bhw" else x[..., None]


@pytest.fixture(scope="session")
def full_optimisation_env():
    """A copy of os.environ for a subprocess that compiles as a user's process does: FAST_COMPILE_FLAGS removed."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if f not in FAST_COMPILE_FLAGS)
    return env


@pytest.fixture(scope="session")
def scene_cache(tmp_path_factory):
    """link(cache) → cache: a fresh data cache whose built-in scenes (its procedural/ folder) are one folder for the
    whole session, so each panorama is rendered once however many tests train on it. Everything else the tests
    cache (test sets, floors, pre-trainings) stays in their own folder."""
    shared = tmp_path_factory.mktemp("scenes")

    def link(cache):
        cache = pathlib.Path(cache)
        cache.mkdir(parents=True, exist_ok=True)
        if not (cache / "procedural").exists():
            (cache / "procedural").symlink_to(shared, target_is_directory=True)
        return cache

    return link


@pytest.fixture(scope="session")
def image_folder():
    """make(root, classes, per_class, size) → root: an image-folder classification set (root/<class>/NN.png), each
    class a flat grey of its own with noise."""

    def make(root, classes=("cat", "dog"), per_class=6, size=(24, 32)):
        import cv2
        import numpy as np

        rng = np.random.default_rng(0)
        for c, name in enumerate(classes):
            (root / name).mkdir(parents=True)
            for i in range(per_class):
                img = np.full((*size, 3), 40 + 150 * c, np.uint8) + rng.integers(0, 20, (*size, 3), dtype=np.uint8)
                cv2.imwrite(str(root / name / f"{i:02d}.png"), img)
        return root

    return make


@pytest.fixture
def captured_run(monkeypatch, tmp_path):
    """captured_run(argv) → the RunConfig `train.py argv` would train (the training itself replaced by a recorder;
    the data cache a fresh folder, where --init-from auto would pre-train)."""
    from darswin_jax.train import loop
    from darswin_jax.train.cli import train_main

    runs = []

    def record(run, workdir, **kw):
        runs.append(run)
        return {"step": run.steps, "steps": run.steps, "interrupted": False, "signal": None}

    monkeypatch.setattr(loop, "train", record)
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))

    def capture(argv):
        assert train_main([*argv, "--workdir", str(tmp_path / "w")]) == 0
        return runs[-1]

    return capture


@pytest.fixture
def run_cli(capsys):
    """run_cli(main, argv) → (exit code, stderr) of a command's main, argparse's own exits included."""

    def run(main, argv):
        try:
            code = main(argv)
        except SystemExit as exit_:  # argparse's own errors
            code = exit_.code
        return code, capsys.readouterr().err

    return run
