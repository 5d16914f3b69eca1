"""The named training recipes: how the shipped model, the smoke check and the published model are trained.

`train.py` and `pretrain.py` parse their flags into these; the experiments and the tests import them, so a recipe
is defined once. The model configurations they name are `models.config.CONFIGS` (a baseline's: tiny or paper).
"""

from __future__ import annotations

import dataclasses

__all__ = [
    "DEFAULT",
    "ESTIMATOR_LENSES",
    "LENS",
    "LENS_QUICK",
    "LensRecipe",
    "PAPER",
    "PRETRAIN",
    "QUICK",
    "RECIPES",
    "PretrainRecipe",
    "Recipe",
    "recipe_for",
]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """A depth training recipe: the model configuration and its optimisation."""

    config: str  # a name of models.config.CONFIGS (or a baseline's config)
    optimizer: str  # "adamw" or "sgd" (train.optim.OPTIMIZERS)
    lr: float
    warmup_steps: int  # linear warm-up before the poly decay (capped at a tenth of a run's steps)
    steps: int
    batch_size: int
    augment: str  # "flip", "published" or "none" (data.augment)
    init_from: str  # "auto": the cached built-in encoder pre-training first; "none": from scratch


@dataclasses.dataclass(frozen=True)
class PretrainRecipe:
    """The encoder pre-training recipe: a classifier on built-in scenes labelled by room size."""

    config: str
    optimizer: str
    lr: float
    warmup_steps: int
    steps: int
    batch_size: int
    augment: str
    classes: int  # room-size classes of the built-in scenes
    panoramas: int  # built-in scenes generated for it (seed 1: none is a depth scene)
    val_images: int  # held-out images scored for top-1


# The shipped recipe (docs/training.md#the-default-recipe): the `default` model, AdamW, after the cached
# pre-training of its encoder.
DEFAULT = Recipe(
    config="default", optimizer="adamw", lr=1e-3, warmup_steps=50, steps=1500, batch_size=16, augment="flip",
    init_from="auto",
)  # fmt: skip
# `--quick`: a pipeline check in a few minutes, from scratch.
QUICK = dataclasses.replace(DEFAULT, steps=400, init_from="none")
# `--config paper`: the published model and recipe unchanged (docs/reference.md#training).
PAPER = Recipe(
    config="paper", optimizer="sgd", lr=0.01, warmup_steps=0, steps=300, batch_size=8, augment="published",
    init_from="none",
)  # fmt: skip
RECIPES: dict[str, Recipe] = {"default": DEFAULT, "quick": QUICK, "paper": PAPER}

# 800 steps: a 1500-step pre-training overfitted its 510 training scenes (validation loss rising after step 800).
PRETRAIN = PretrainRecipe(
    config="default", optimizer="adamw", lr=1e-3, warmup_steps=50, steps=800, batch_size=32, augment="flip",
    classes=8, panoramas=600, val_images=64,
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class LensRecipe:
    """The lens-estimator recipe (`train.py --task lens`): the estimator's config, the lenses it is shown, its
    optimisation and its data."""

    config: str  # a name of models.lens_estimator.ESTIMATOR_CONFIGS
    lenses: str  # a data.LensMixture text: each training image's lens is drawn from it
    optimizer: str
    lr: float
    warmup_steps: int
    steps: int
    batch_size: int
    augment: str
    render_size: int  # the fisheye render before the resize to the estimator's input
    val_images: int
    scenes: str  # the built-in scenes' style (data.procedural.SCENE_STYLES)


# The lenses the estimator learns from: the unified lens over ξ ∈ [0, 3] (perspective-like through to beyond the
# real fisheyes' 1.7-2.3), equidistant and equisolid lenses, and a box of Kannala-Brandt lenses (equivalent ξ
# 1.1-3.4) that is monotone over the 175° FOV at every corner. Stereographic is unified ξ = 1 exactly. Where the
# image says little the estimate leans to this prior: 40 % on ξ ∈ [0, 1] halved the δ1 lost there against ξ uniform
# on [0, 3] (docs/results/lens_estimator).
ESTIMATOR_LENSES = (
    "mix:0.4*unified:0.0..1.0|0.2*unified:1.0..3.0|0.1*equidistant|0.1*equisolid"
    "|0.2*kb:-0.05..0.05,-0.01..0.01,-0.002..0.002,0.0"
)
# The randomised scenes: trained on the classic ones, the estimator learned their style as well as the lens (its ξ
# error on the held-out style 0.69 against 0.32 trained on random; docs/results/lens_estimator).
LENS = LensRecipe(
    config="default", lenses=ESTIMATOR_LENSES, optimizer="adamw", lr=2e-3, warmup_steps=50, steps=400,
    batch_size=32, augment="flip-noise", render_size=512, val_images=64, scenes="random",
)  # fmt: skip
LENS_QUICK = dataclasses.replace(LENS, steps=50)  # train.py --task lens --quick: a pipeline check


def recipe_for(model: str = "darswin-unet", config: str | None = None, *, quick: bool = False) -> Recipe:
    """The recipe `train.py --model MODEL --config CONFIG [--quick]` starts from, before its other flags.

    "paper" is the published recipe; any other config trains with the default recipe. A baseline
    (docs/model.md#baselines) gets that recipe with its own `tiny` config and from scratch (its encoder's
    pre-training was not measured as a default: `--init-from auto` asks for it)."""
    recipe = PAPER if config == "paper" else DEFAULT
    if model != "darswin-unet":
        recipe = dataclasses.replace(recipe, config=config or "tiny", init_from="none")
    elif config is not None:
        recipe = dataclasses.replace(recipe, config=config)
    if quick:
        recipe = dataclasses.replace(recipe, steps=QUICK.steps, init_from=QUICK.init_from)
    return recipe
