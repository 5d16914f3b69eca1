"""The seeded train/test split (darswin_jax.data.split)."""

import pytest

from darswin_jax.data.split import split_names


def test_split_names_rules():
    s = split_names([f"n{i}" for i in range(7)], seed=3)
    assert len(s["test"]) == 1 and len(s["train"]) == 6
    assert split_names(list("ba"), seed=0) == split_names(list("ab"), seed=0)  # order-independent
    with pytest.raises(ValueError, match="unique"):
        split_names(["a", "a", "b"])
    with pytest.raises(ValueError, match="at least 2"):
        split_names(["a"])
    with pytest.raises(ValueError, match="test_fraction"):
        split_names(["a", "b"], test_fraction=1.0)
