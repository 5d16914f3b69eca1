"""Test set-up shared by all modules: the package on the path, XLA:CPU flags, golden data location."""

import os
import pathlib
import sys

# A small-axis reduction fused after a gather is 10-50x slow on XLA:CPU (jax issue 37465); see shared/jax_notes.md §0.
_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402

GOLDEN = pathlib.Path(os.environ.get("DARSWIN_GOLDEN", ROOT.parent / "shared" / "golden"))


@pytest.fixture(scope="session")
def golden_dir() -> pathlib.Path:
    if not GOLDEN.is_dir():
        pytest.fail(f"golden reference data not found at {GOLDEN} (set DARSWIN_GOLDEN)")
    return GOLDEN
