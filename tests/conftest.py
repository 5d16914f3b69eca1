"""Test set-up shared by all modules: the package on the path, XLA:CPU flags, golden data location."""

import os
import pathlib
import sys

# A small-axis reduction fused after a gather is 10-50x slow on XLA:CPU (jax issue 37465);
# see docs/performance.md#slow-reduce-fusion.
_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402

# The authors' reference values, part of the repository (tests/golden/README.md says how each was made).
GOLDEN = pathlib.Path(__file__).resolve().parent / "golden"


@pytest.fixture(scope="session")
def golden_dir() -> pathlib.Path:
    return GOLDEN
