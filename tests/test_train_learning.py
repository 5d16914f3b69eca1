"""Learning works: the default model and optimiser, trained for a minute on a few dozen fixed fisheyes, must fit
them far better than any image-blind predictor can.

The image-blind reference is the per-pixel mean depth map of the same images (the best predictor that ignores
the image, up to the loss's own scale tolerance); its SILog on these images is what a network that learns only
the scenes' prior reaches. A change that stops the network from reading the image (a broken gradient, a
disconnected path, a dead optimiser) leaves the loss near that value and fails here.
"""

import numpy as np
import pytest

from darswin_jax import data
from darswin_jax.models.io import build_model
from darswin_jax.train import silog_loss
from darswin_jax.train.loop import Trainer
from darswin_jax.train.recipes import DEFAULT

IMAGES = 32
BATCH = 8
STEPS = 150


@pytest.fixture(scope="module")
def fisheyes(tmp_path_factory):
    source = data.open_source(None, count=12, cache=tmp_path_factory.mktemp("cache"), progress=False)
    rng = np.random.default_rng(0)
    train = source.split_indices("train")
    images, depths, masks, xis = [], [], [], []
    for j in range(IMAGES):
        xi = float(rng.uniform(0.5, 0.7))
        rgb, depth, mask = data.render_sample(
            source, int(train[j % len(train)]), xi, yaw_deg=float(rng.uniform(0, 360)), render_size=128
        )
        images.append(data.normalize_rgb(rgb))
        depths.append(depth)
        masks.append(mask)
        xis.append(xi)
    return {
        "image": np.stack(images).astype(np.float32),
        "depth": np.stack(depths).astype(np.float32),
        "mask": np.stack(masks),
        "xi": np.asarray(xis, np.float32),
    }


def _silog_per_batch(pred, batch):
    return float(
        np.mean(
            [
                silog_loss(pred[i : i + BATCH], batch["depth"][i : i + BATCH], batch["mask"][i : i + BATCH])
                for i in range(0, IMAGES, BATCH)
            ]
        )
    )


def test_default_recipe_fits_fixed_fisheyes_far_below_the_image_blind_prior(fisheyes):
    recipe = DEFAULT
    model, config = build_model("darswin-unet", recipe.config, {}, seed=0)
    trainer = Trainer(
        model,
        "darswin-unet",
        config,
        max_steps=STEPS,
        base_lr=recipe.lr,
        optimizer=recipe.optimizer,
        warmup_steps=min(recipe.warmup_steps, STEPS // 10),
    )
    losses = []
    for step in range(STEPS):
        i = (step * BATCH) % IMAGES
        losses.append(float(trainer.step({k: v[i : i + BATCH] for k, v in fisheyes.items()})))
    assert np.all(np.isfinite(losses))

    count = fisheyes["mask"].sum(0)
    mean_map = np.where(count > 0, (fisheyes["depth"] * fisheyes["mask"]).sum(0) / np.maximum(count, 1), 1.0)
    blind = _silog_per_batch(np.broadcast_to(mean_map, fisheyes["depth"].shape), fisheyes)
    fitted = _silog_per_batch(trainer.predict(fisheyes["image"], fisheyes["xi"]), fisheyes)
    assert blind > 0.15  # the scenes vary: a blind predictor cannot fit them
    assert fitted < 0.5 * blind, (fitted, blind, losses[:5], losses[-5:])
