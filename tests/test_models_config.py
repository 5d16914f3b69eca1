"""models.config: the named configurations, their validation, the removed fields, the stage geometry."""

import json

import jax
import numpy as np
import pytest
from flax import nnx

from darswin_jax import models
from darswin_jax.models import swin
from darswin_jax.models.config import REMOVED_FIELDS, stage_geometry

# A two-stage tiny model: for properties of one part (the head, the embedding, a stage's option), half the compile.
TWO_STAGES = {"depths": (2, 2), "num_heads": (1, 1)}


# ---------------------------------------------------------------------------------------------------------------
# Configurations


def test_paper_parameter_count_matches_published(golden_dir):
    expected = json.loads((golden_dir / "model_full_params.json").read_text())["total_parameters"]
    model = nnx.eval_shape(lambda: models.DarSwinUnet(models.get_config("paper"), rngs=nnx.Rngs(0)))
    assert models.count_params(model) == expected == 84_406_272


def test_get_config_overrides_and_errors():
    cfg = models.get_config("small", embed_dim=48, depths=[2, 2, 4, 2], num_heads=(1, 2, 3, 6))
    assert (cfg.embed_dim, cfg.depths, cfg.num_heads) == (48, (2, 2, 4, 2), (1, 2, 3, 6))
    with pytest.raises(ValueError, match="unknown ModelConfig field"):
        models.get_config("tiny", embed=3)
    with pytest.raises(ValueError, match="unknown model config"):
        models.get_config("huge")
    with pytest.raises(ValueError, match="even number of blocks"):
        models.get_config("tiny", depths=(2, 3, 2, 2))
    with pytest.raises(ValueError, match="not divisible by num_heads"):
        models.get_config("tiny", num_heads=(3, 1, 2, 4))
    with pytest.raises(ValueError, match="azimuth_cuts"):
        models.get_config("tiny", azimuth_cuts=48)
    assert models.get_config("tiny", remat=[0, 2]).remat == (0, 2)  # a JSON list from --override
    for bad in ((4,), "all", (0.5,)):
        with pytest.raises(ValueError, match="ModelConfig.remat"):
            models.get_config("tiny", remat=bad)


@pytest.mark.parametrize("field", sorted(REMOVED_FIELDS))
def test_removed_fields_load_from_old_runs_at_their_old_default_only(field):
    from darswin_jax.models.io import model_config

    default = REMOVED_FIELDS[field]
    with pytest.raises(ValueError, match="unknown ModelConfig field"):
        models.get_config("tiny", **{field: default})
    # An old run.json's overrides (JSON: a list for a tuple) with the field at its old default load without it.
    old = {"head_kernel": 1, field: list(default) if isinstance(default, tuple) else default}
    assert model_config("darswin-unet", "tiny", old) == models.get_config("tiny", head_kernel=1)
    assert field in old  # the caller's dict is left alone
    message = rf"ModelConfig.{field} was removed \(it measured level or worse, docs/training.md\); `git checkout a41ef"
    with pytest.raises(ValueError, match=message):
        model_config("darswin-unet", "tiny", {field: 7})  # any other value


@pytest.mark.slow
def test_an_old_run_with_a_removed_field_at_its_default_loads(tmp_path):
    from darswin_jax.models.io import load_run, save_model

    model = models.DarSwinUnet(models.get_config("tiny", **TWO_STAGES), rngs=nnx.Rngs(0))
    workdir = save_model(model, tmp_path / "run", base="tiny")
    run = json.loads((workdir / "run.json").read_text())
    run["overrides"].update({field: default for field, default in REMOVED_FIELDS.items()})
    (workdir / "run.json").write_text(json.dumps(run))
    loaded, config, _, _ = load_run(workdir)
    assert config == model.config
    params = [jax.tree.leaves(nnx.state(m, nnx.Param)) for m in (loaded, model)]
    for a, b in zip(*params, strict=True):
        np.testing.assert_array_equal(a, b)


def test_stage_geometry_published_rules():
    cfg = models.get_config("paper")
    geos = [stage_geometry(cfg, i) for i in range(4)]
    assert [g.grid for g in geos] == [(16, 64), (16, 16), (16, 4), (16, 1)]
    assert [g.window for g in geos] == [(1, 16), (1, 16), (4, 4), (16, 1)]
    assert [g.shift for g in geos] == [(1, 4), (1, 4), (1, 4), (4, 1)]
    assert [(g.rows_azimuth, g.rows_radial) for g in geos] == [(31, 1), (31, 1), (7, 7), (1, 31)]
    # Only the real rolls are executed: azimuth 4 in stages 0/1, radial 1 in stage 2, radial 4 in stage 3.
    assert [swin.executed_shift(g) for g in geos] == [(0, 4), (0, 4), (1, 0), (4, 0)]
