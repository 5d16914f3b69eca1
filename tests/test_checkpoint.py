"""Checkpoint manager: round trip of model, BatchNorm statistics, RNG and optimiser state; keep-last-K; atomicity."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from darswin_jax.checkpoint import Checkpointer, latest_checkpoint_step
from darswin_jax.train import make_optimizer


class Tiny(nnx.Module):
    def __init__(self, rngs: nnx.Rngs):
        self.lin = nnx.Linear(3, 4, rngs=rngs)
        self.bn = nnx.BatchNorm(4, rngs=rngs)
        self.drop = nnx.Dropout(0.5, rngs=rngs)

    def __call__(self, x):
        return self.drop(self.bn(self.lin(x)))


def make_state(seed):
    model = Tiny(nnx.Rngs(params=seed, dropout=seed + 100))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    tx = make_optimizer(10)
    return graphdef, tx, {"params": params, "rest": rest, "opt": tx.init(params)}


def train_step(graphdef, tx, state, x):
    def loss_fn(params):
        model = nnx.merge(graphdef, params, state["rest"], copy=True)
        y = model(x)
        _, _, rest = nnx.split(model, nnx.Param, ...)
        return jnp.mean(y**2), rest

    (loss, rest), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
    updates, opt = tx.update(grads, state["opt"], state["params"])
    return {"params": optax.apply_updates(state["params"], updates), "rest": rest, "opt": opt}, loss


def leaves_equal(a, b):
    def eq(x, y):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        return bool(np.array_equal(np.asarray(x), np.asarray(y)))

    return all(jax.tree.leaves(jax.tree.map(eq, a, b)))


@pytest.mark.slow
def test_round_trip_restores_everything_and_next_losses_are_identical(tmp_path):
    graphdef, tx, state = make_state(0)
    step = jax.jit(lambda s, x: train_step(graphdef, tx, s, x))
    x = jax.random.normal(jax.random.key(1), (8, 3))
    for _ in range(3):
        state, _ = step(state, x)
    with Checkpointer(tmp_path / "ckpt") as ck:
        ck.save(3, {"state": state}, {"step": 3, "loader": {"epoch": 1, "position": 17}})
    continued = []
    s = state
    for _ in range(3):
        s, loss = step(s, x)
        continued.append(float(loss))

    _, _, fresh = make_state(7)  # a different init: everything must come from the checkpoint
    assert not leaves_equal(fresh["params"], state["params"])
    with Checkpointer(tmp_path / "ckpt") as ck:
        restored, meta = ck.restore({"state": fresh})
        restored = restored["state"]
    assert meta == {"step": 3, "loader": {"epoch": 1, "position": 17}}
    assert leaves_equal(restored, state)  # params, BatchNorm stats, dropout key and count, momentum, step count
    # Abstract templates (what models.load_run restores into): the typed dropout key comes back a key.
    abstract = jax.eval_shape(lambda: make_state(7)[2])
    with Checkpointer(tmp_path / "ckpt") as ck:
        from_shapes = ck.restore({"state": abstract})[0]["state"]
    assert jax.tree.map(lambda x: x.dtype, from_shapes) == jax.tree.map(lambda x: x.dtype, state)
    assert leaves_equal(from_shapes, state)
    resumed = []
    for _ in range(3):
        restored, loss = step(restored, x)
        resumed.append(float(loss))
    assert resumed == continued


def test_keeps_last_k_and_save_every(tmp_path):
    _, _, state = make_state(0)
    with Checkpointer(tmp_path, max_to_keep=2, save_every=5) as ck:
        saved = [s for s in range(1, 21) if ck.maybe_save(s, {"state": state}, {"step": s})]
        assert saved == [5, 10, 15, 20]
        assert ck.all_steps() == [15, 20]
        ck.save(20, {"state": state}, {"step": 20, "again": True})  # re-saving a step replaces it
        assert ck.restore_meta() == {"step": 20, "again": True}
    assert latest_checkpoint_step(tmp_path) == 20


def test_interrupted_save_leaves_previous_checkpoint_usable(tmp_path):
    _, _, state = make_state(0)
    with Checkpointer(tmp_path) as ck:
        ck.save(4, {"state": state}, {"step": 4})
    # What a kill in the middle of saving step 8 leaves behind: orbax's partial temporary folder.
    shutil.copytree(tmp_path / "4", tmp_path / "8.orbax-checkpoint-tmp-1234")
    for partial in (tmp_path / "8.orbax-checkpoint-tmp-1234").rglob("*"):
        if partial.is_file() and partial.stat().st_size > 0:
            partial.write_bytes(partial.read_bytes()[: partial.stat().st_size // 2])
    with Checkpointer(tmp_path) as ck:
        assert ck.latest_step() == 4
        restored, meta = ck.restore({"state": make_state(3)[2]})
        restored = restored["state"]
    assert meta["step"] == 4 and leaves_equal(restored, state)


def test_errors_are_clear(tmp_path):
    _, _, state = make_state(0)
    with Checkpointer(tmp_path / "empty") as ck:
        with pytest.raises(FileNotFoundError, match="no checkpoint"):
            ck.restore({"state": state})
        ck.save(1, {"state": state}, {"step": 1})
        with pytest.raises(FileNotFoundError, match="step 2"):
            ck.restore({"state": state}, step=2)
        other = {"params": {"w": jnp.zeros((5, 5))}}
        with pytest.raises(ValueError, match="does not match"):
            ck.restore({"state": other})
    with pytest.raises(ValueError, match="max_to_keep"):
        Checkpointer(tmp_path / "x", max_to_keep=0)
    assert latest_checkpoint_step(tmp_path / "missing") is None


def test_items_restore_independently(tmp_path):
    _, _, state = make_state(0)
    with Checkpointer(tmp_path) as ck:
        ck.save(2, {"model": {"params": state["params"]}, "opt": state["opt"]}, {"step": 2})
        restored, meta = ck.restore({"model": {"params": make_state(5)[2]["params"]}})
        with pytest.raises(ValueError, match="reserved"):
            ck.save(3, {"meta": state["opt"]}, {})
    assert set(restored) == {"model"} and meta == {"step": 2}
    assert leaves_equal(restored["model"]["params"], state["params"])
