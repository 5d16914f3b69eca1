"""The training loop (darswin_jax.train.loop). Data parallelism: 4 simulated CPU devices give the same losses and
parameters as 1 device; several processes together train on the single-process run's batches. The training bar's
postfix.

The device test runs in a subprocess: the device count must be fixed before JAX starts, and must not change the
other tests'. So does the learning test (the default recipe fits fixed fisheyes), which compiles for speed of
execution: it runs 100 steps, where the rest of the suite compiles cheaply (tests/conftest.py).
"""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from darswin_jax import data
    from darswin_jax.train.inference import data_mesh
    from darswin_jax.train.loop import Trainer, _train_step
    from darswin_jax.models.io import build_model

    devices = jax.devices()
    assert len(devices) == 4, devices
    source = data.open_source(None, count=12, height=64, progress=False)
    with data.Loader(source, split="train", batch_size=4, xi_range=(0.5, 0.7), seed=1, render_size=64) as ld:
        it = iter(ld)
        batches = [next(it) for _ in range(3)]
    out = {}
    trainers = {}
    for n in (1, 4):
        model, config = build_model("darswin-unet", "tiny", {"depths": (2, 2), "num_heads": (1, 1)}, seed=0)
        trainers[n] = Trainer(model, "darswin-unet", config, max_steps=10, mesh=data_mesh(devices[:n]))
    out[1] = [float(trainers[1].step(b)) for b in batches]
    # The 4-device step through its ahead-of-time compilation, whose HLO is checked for the gradient all-reduce.
    t = trainers[4]
    sharded = t.shard(batches[0])
    compiled = _train_step.lower(t.params, t.rest, t.opt_state, sharded, spec=t.spec).compile()
    hlo = compiled.as_text()
    out[4] = []
    for b in batches:
        t.params, t.rest, t.opt_state, loss = compiled(t.params, t.rest, t.opt_state, t.shard(b))
        out[4].append(float(loss))
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(trainers[1].params), jax.tree.leaves(trainers[4].params)))
    print("RESULT " + json.dumps({
        "loss1": out[1], "loss4": out[4], "param_diff": diff,
        "all_reduce": "all-reduce" in hlo,
        "batch_devices": len(sharded["image"].sharding.device_set),
        "param_replicated": all(x.sharding.is_fully_replicated for x in jax.tree.leaves(trainers[4].params)),
    }))
    """
)


def _run_script(script: str, env: dict[str, str], cache, timeout: int) -> dict:
    """Runs `script` in a fresh Python with this checkout on its path and `cache` as its data cache → the JSON
    object of its last "RESULT " line."""
    env = dict(env, DARSWIN_CACHE=str(cache))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [ROOT, env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT ") :])


@pytest.fixture(scope="module")
def result(scene_cache, tmp_path_factory):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    return _run_script(SCRIPT, env, scene_cache(tmp_path_factory.mktemp("cache")), timeout=600)


@pytest.mark.slow
def test_four_devices_give_the_same_losses_as_one(result):
    assert len(result["loss1"]) == 3
    for a, b in zip(result["loss1"], result["loss4"], strict=True):
        assert abs(a - b) <= 1e-6, (result["loss1"], result["loss4"])
    # Per-shard gradient sums all-reduced vs one sum, in float32: 3 steps leave ~1e-6 on unit-scale parameters
    # (LayerNorm/BatchNorm scales), ~10 ulps; a wrong all-reduce (a mean missing, a shard dropped) is far larger.
    assert result["param_diff"] <= 5e-6


@pytest.mark.slow
def test_batch_is_sharded_state_replicated_gradients_all_reduced(result):
    assert result["batch_devices"] == 4
    assert result["param_replicated"]
    assert result["all_reduce"]


def test_processes_shards_together_are_the_single_process_batches(scene_cache, tmp_path, monkeypatch):
    """Multi-host: the training loader of each of 2 simulated processes (jax.process_index / process_count as
    jax.distributed would report them) gives its half of every global batch, and the halves concatenated are the
    batches of the one-process run with the same seed."""
    import jax
    import numpy as np

    from darswin_jax.rundir import RunConfig
    from darswin_jax.train import loop

    monkeypatch.setenv("DARSWIN_CACHE", str(scene_cache(tmp_path / "cache")))
    run = RunConfig(
        xi_range=(0.5, 0.7),
        batch_size=4,
        seed=3,
        val_images=0,
        data_options={"count": 12, "height": 32, "progress": False},
        loader_options={"render_size": 64, "augment": "published"},
    )

    def batches(index, count, n=3):
        monkeypatch.setattr(jax, "process_index", lambda: index)
        monkeypatch.setattr(jax, "process_count", lambda: count)
        _, loader, _ = loop._open_data(run, batch_size=run.batch_size // count)
        try:
            it = iter(loader)
            return len(loader), [next(it) for _ in range(n)]
        finally:
            loop._close(loader)

    n_one, one = batches(0, 1)
    shards = [batches(i, 2) for i in range(2)]
    assert [n for n, _ in shards] == [n_one, n_one]  # an epoch has as many (global) steps either way
    for step, whole in enumerate(one):
        parts = [b[step] for _, b in shards]
        assert all(len(p["xi"]) == 2 for p in parts)
        for key in ("image", "depth", "mask", "xi"):
            np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), whole[key], err_msg=key)
    # Not the same batch twice: the two processes' shards differ.
    assert not np.array_equal(shards[0][1][0]["xi"], shards[1][1][0]["xi"])


def test_the_training_bar_shows_loss_lr_images_per_second_validation_and_eta():
    import io

    from rich.console import Console

    from darswin_jax._progress import Progress
    from darswin_jax.train.loop import _postfix

    buf = io.StringIO()
    bar = Progress(400, console=Console(file=buf, width=100, force_terminal=False, color_system=None), desc="train",
                   unit="step", initial=100, plain_interval_s=0.0)  # fmt: skip
    record = {"step": 110, "loss": 0.3104, "lr": 0.0098, "images_per_s": 41.37, "val_delta1": 0.4447}
    bar.set_postfix(**_postfix(record, record["loss"], record["lr"]))
    bar.update(10)
    bar.close()
    line = buf.getvalue().splitlines()[-1]
    assert line.startswith("train") and "110/400" in line and " < " in line and "step/s" in line
    for shown in ("loss=0.3104", "lr=9.80e-03", "img/s=41.4", "val_d1=0.445"):
        assert shown in line, line


# The learning test: the shipped default recipe's model and optimiser on 8 fixed fisheyes, 100 steps of batch 4, in a
# subprocess compiled at XLA's optimisation level 1, which runs these steps as fast as the default level 2 and compiles
# faster (the same losses to the last digit; docs/performance.md#test-suite).
LEARNING = textwrap.dedent(
    """
    import json
    import numpy as np
    from darswin_jax import data
    from darswin_jax.models.io import build_model
    from darswin_jax.train import silog_loss
    from darswin_jax.train.loop import Trainer
    from darswin_jax.train.recipes import DEFAULT

    IMAGES, BATCH, STEPS = 8, 4, 100
    source = data.open_source(None, count=12, progress=False)
    rng = np.random.default_rng(0)
    train = source.split_indices("train")
    fish = {"image": [], "depth": [], "mask": [], "xi": []}
    for j in range(IMAGES):
        xi = float(rng.uniform(0.5, 0.7))
        rgb, depth, mask = data.render_sample(
            source, int(train[j % len(train)]), xi, yaw_deg=float(rng.uniform(0, 360)), render_size=128
        )
        for key, value in zip(fish, (data.normalize_rgb(rgb), depth, mask, xi)):
            fish[key].append(value)
    fish = {k: np.stack(v) if k == "mask" else np.asarray(v, np.float32) for k, v in fish.items()}

    def silog_per_batch(pred):
        return float(np.mean([silog_loss(pred[i : i + BATCH], fish["depth"][i : i + BATCH], fish["mask"][i : i + BATCH])
                              for i in range(0, IMAGES, BATCH)]))

    model, config = build_model("darswin-unet", DEFAULT.config, {}, seed=0)
    trainer = Trainer(model, "darswin-unet", config, max_steps=STEPS, base_lr=DEFAULT.lr, optimizer=DEFAULT.optimizer,
                      warmup_steps=min(DEFAULT.warmup_steps, STEPS // 10))
    losses = []
    for step in range(STEPS):
        i = (step * BATCH) % IMAGES
        losses.append(float(trainer.step({k: v[i : i + BATCH] for k, v in fish.items()})))
    count = fish["mask"].sum(0)
    mean_map = np.where(count > 0, (fish["depth"] * fish["mask"]).sum(0) / np.maximum(count, 1), 1.0)
    blind = silog_per_batch(np.broadcast_to(mean_map, fish["depth"].shape))
    fitted = silog_per_batch(np.asarray(trainer.predict(fish["image"], fish["xi"])))
    print("RESULT " + json.dumps({"losses": losses, "blind": blind, "fitted": fitted}))
    """
)


@pytest.mark.slow
def test_default_recipe_fits_fixed_fisheyes_far_below_the_image_blind_prior(
    scene_cache, tmp_path, full_optimisation_env
):
    env = dict(full_optimisation_env)
    env["XLA_FLAGS"] = " ".join([*env.get("XLA_FLAGS", "").split(), "--xla_backend_optimization_level=1"])
    result = _run_script(LEARNING, env, scene_cache(tmp_path / "cache"), timeout=900)
    losses, blind, fitted = result["losses"], result["blind"], result["fitted"]
    assert len(losses) == 100 and np.all(np.isfinite(losses))
    assert blind > 0.15  # the scenes vary: a blind predictor cannot fit them
    assert fitted < 0.5 * blind, (fitted, blind, losses[:5], losses[-5:])
