"""Test set-up shared by all modules: the package on the path, golden data location."""

import pathlib
import sys

# No XLA flags: the tests run as a user's process does (docs/performance.md#slow-reduce-fusion: the YNN reduce-fusion
# flag makes no measured difference to the package).
ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402

# The authors' reference values, part of the repository (tests/golden/README.md says how each was made).
GOLDEN = pathlib.Path(__file__).resolve().parent / "golden"


@pytest.fixture(scope="session")
def golden_dir() -> pathlib.Path:
    return GOLDEN
