"""Weight converter: golden end-to-end parity with the published PyTorch model, key checking, CLI, save/load."""

import json

import jax
import numpy as np
import pytest
from flax import nnx

from darswin_jax import models
from darswin_jax.models import convert

TOL = 1e-4


@pytest.fixture(scope="module")
def diffs(golden_dir):
    return convert.check_file(golden_dir / "model_small.npz", tol=TOL, verbose=False)


@pytest.mark.slow
def test_golden_output_and_every_intermediate(diffs, golden):
    inputs = {"x", "dist", "cl", "cl_d2", "config", "final_expand_idx"}
    stored = {k for k in golden if not k.startswith("param/")} - inputs
    assert stored <= set(diffs), f"intermediates not compared: {stored - set(diffs)}"
    bad = {k: v for k, v in diffs.items() if not v <= TOL}
    assert not bad, f"max |ours - published| above {TOL}: {bad}"


def test_config_read_from_shapes(golden):
    sd = convert.strip_prefixes({k: v for k, v in golden.items() if k.startswith("param/")})
    cfg = convert.config_from_state_dict(sd)
    assert (cfg.embed_dim, cfg.depths, cfg.num_heads) == (32, (2, 2, 2, 2), (1, 2, 4, 8))
    assert cfg.head_bn_eps == 32.0  # the published BatchNorm2d(C, C) eps, which the checkpoints depend on


def test_published_names_and_shapes_of_the_paper_model(golden_dir):
    """Every state_dict entry of the full published model is consumed, with the shapes we expect."""
    listing = json.loads((golden_dir / "model_full_params.json").read_text())["entries"]
    published = {e["name"].removeprefix("swin_unet."): tuple(e["shape"]) for e in listing}
    cfg = models.get_config("paper")
    table = convert._expected(cfg)
    ours = {name: convert._torch_shape(shape, layout) for name, (_, layout, shape, _) in table.items()}
    masks = convert._mask_names(cfg)
    ours.update({name: m.shape for name, m in masks.items()})
    ours.update({n: () for n in published if n.endswith("num_batches_tracked")})
    assert ours == published


def _golden_sd(golden):
    return {k: v for k, v in golden.items() if k.startswith("param/")}


def test_conversion_errors_name_every_bad_key(golden):
    sd = convert.strip_prefixes(_golden_sd(golden))
    cfg = convert.config_from_state_dict(sd)
    broken = dict(sd)
    del broken["layers.1.blocks.0.attn.qkv.weight"]
    del broken["final.weight"]
    broken["layers.9.blocks.0.extra"] = np.zeros(3, np.float32)
    broken["up.n.weight"] = np.zeros((32, 32, 2, 5), np.float32)
    broken["layers.0.blocks.1.attn_mask"] = np.zeros((64, 16, 16), np.float32)
    with pytest.raises(convert.ConversionError) as err:
        convert.convert_state_dict(broken, cfg)
    msg = str(err.value)
    for piece in ("missing: layers.1.blocks.0.attn.qkv.weight", "missing: final.weight",
                  "unexpected: layers.9.blocks.0.extra", "up.n.weight: shape (32, 32, 2, 5), expected (32, 32, 5, 2)",
                  "layers.0.blocks.1.attn_mask"):  # fmt: skip
        assert piece in msg
    with pytest.raises(convert.ConversionError, match="not a DarSwin-Unet"):
        convert.config_from_state_dict({"foo": np.zeros(1)})


def test_layouts_are_transposed_not_copied(golden):
    sd = convert.strip_prefixes(_golden_sd(golden))
    ours = convert.convert_state_dict(sd, convert.config_from_state_dict(sd))
    stage = ours["encoder"]["stages"][1]
    np.testing.assert_array_equal(stage["qkv_kernel"][1], sd["layers.1.blocks.1.attn.qkv.weight"].T)
    np.testing.assert_array_equal(stage["a_p"][0], sd["layers.1.blocks.0.attn.a_p"])  # published row order kept
    np.testing.assert_array_equal(ours["expansion"]["n_kernel"][3, 1], sd["up.n.weight"][:, :, 3, 1])
    np.testing.assert_array_equal(ours["head"]["conv2_kernel"][0, 2], sd["output.conv.2.weight"][:, :, 0, 2].T)
    np.testing.assert_array_equal(ours["head"]["bn1"]["var"], sd["output.bn.1.running_var"])


@pytest.mark.slow
def test_cli_check_passes_on_golden_and_fails_on_a_perturbed_weight(golden_dir, golden, tmp_path, capsys, diffs):
    assert convert.main(["--check", str(golden_dir / "model_small.npz")]) == 0
    assert "OK" in capsys.readouterr().out
    bad = dict(golden)
    bad["param/swin_unet.layers.2.blocks.1.attn.a_r"] = golden["param/swin_unet.layers.2.blocks.1.attn.a_r"] + 0.5
    path = tmp_path / "bad.npz"
    np.savez(path, **bad)
    assert convert.main(["--check", str(path)]) == 1
    assert "FAIL" in capsys.readouterr().out
    with pytest.raises(FileNotFoundError):
        convert.main(["--check", str(tmp_path / "missing.npz")])


@pytest.mark.slow
def test_convert_writes_a_loadable_workdir(golden_dir, tmp_path, golden, diffs):
    """npz in → orbax workdir out (the training-run layout) → the same model back, published BN eps included."""
    out = tmp_path / "published"
    assert convert.main([str(golden_dir / "model_small.npz"), "--out", str(out)]) == 0
    assert (out / "run.json").is_file() and (out / "checkpoints" / "0").is_dir()
    model = models.load_model(out)
    assert model.config.head_bn_eps == 32.0 and model.config.embed_dim == 32
    image, xi, table = convert.golden_inputs(golden)
    depth, _ = convert.golden_forward(model, image, xi, table)
    np.testing.assert_allclose(np.asarray(depth), golden["out"][:, 0], atol=TOL)


def test_pth_input_through_torch(tmp_path, golden):
    torch = pytest.importorskip("torch")
    sd = {k.removeprefix("param/"): torch.from_numpy(v) for k, v in _golden_sd(golden).items()}
    path = tmp_path / "epoch_499.pth"
    torch.save({"epoch": 499, "model_state_dict": sd}, path)
    loaded = convert.load_state_dict(path)
    np.testing.assert_array_equal(loaded["up.m.weight"], golden["param/swin_unet.up.m.weight"])


def test_unknown_file_types_are_refused(tmp_path):
    path = tmp_path / "weights.bin"
    path.write_bytes(b"\0")
    with pytest.raises(ValueError, match="expected .npz or .pth"):
        convert.load_state_dict(path)
    with pytest.raises(FileNotFoundError):
        convert.load_state_dict(tmp_path / "nope.npz")


@pytest.mark.slow
def test_converted_params_count(golden):
    model = convert.load_published(_golden_sd(golden))
    n = sum(v.size for k, v in golden.items() if k.startswith("param/") and "attn_mask" not in k
            and "running" not in k and "num_batches" not in k)  # fmt: skip
    assert models.count_params(model) == n
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
