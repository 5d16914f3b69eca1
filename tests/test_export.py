"""darswin_jax.export: ONNX and StableHLO artefacts reloaded (onnxruntime, plain JAX in a process without this
package) give the JAX model's depth; the metadata reads back; bad requests fail in one line."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from flax import nnx

pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")

import onnxruntime  # noqa: E402

from darswin_jax import export  # noqa: E402
from darswin_jax.checkpoint import Checkpointer  # noqa: E402
from darswin_jax.lens import UnifiedLens  # noqa: E402
from darswin_jax.models.io import build_model  # noqa: E402
from darswin_jax.rundir import RunConfig, checkpoint_dir  # noqa: E402
from darswin_jax.train.cli import predict_main  # noqa: E402
from darswin_jax.train.inference import Predictor  # noqa: E402
from darswin_jax.train.predict import lens_table  # noqa: E402

TOL = 1e-4  # metres, max abs (the bound)
# Two stages of each model: the export path is the same at every depth, the conversion twice as fast.
SMALL = {"depths": (2, 2), "num_heads": (1, 1)}


def _make_run(root, model_name, config_name, overrides, *, steps=1, saved=1):
    """A run folder of a fresh model (seed 0) with one checkpoint at step `saved` of `steps`."""
    model, _ = build_model(model_name, config_name, overrides, seed=0)
    root.mkdir(parents=True)
    run = RunConfig(xi_range=(0.5, 0.7), model=model_name, config=config_name, overrides=overrides, steps=steps)
    (root / "run.json").write_text(json.dumps(run.to_json()))
    _, params, rest = nnx.split(model, nnx.Param, ...)
    with Checkpointer(checkpoint_dir(root)) as ck:
        ck.save(saved, {"model": {"params": params, "rest": rest}}, {"step": saved})
    return root


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("export_runs")
    return {
        "default": _make_run(root / "default", "darswin-unet", "default", dict(SMALL)),
        "cnn": _make_run(root / "cnn", "cnn-unet", "tiny", {}),
        "small": _make_run(root / "small", "darswin-unet", "small", {"depths": (2, 2), "num_heads": (1, 2)}),
    }


@pytest.fixture(scope="module")
def baked(runs, tmp_path_factory):
    """The default run exported to ONNX for ξ = 0.6 (export_run's metadata, the file): two tests read one export."""
    out = tmp_path_factory.mktemp("baked") / "default.onnx"
    return export.export_run(runs["default"], fmt="onnx", out=out, lens="unified:0.6"), out


def _images(n, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 64, 64, 3)).astype(np.float32)


def _jax_depth(run, images, curve):
    from darswin_jax.models.io import load_run

    model, config, cfg, _ = load_run(run)
    return Predictor(model, cfg.model, config).predict(images, curve)


def _ort(path, feeds):
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["depth"], feeds)[0]


@pytest.mark.slow
def test_onnx_with_a_baked_lens_gives_the_jax_depth_at_every_batch_size(runs, baked):
    meta, out = baked
    images = _images(8)
    want = _jax_depth(runs["default"], images, np.full(8, 0.6, np.float32))
    for b in (1, 3, 8):  # one file, any batch
        got = _ort(out, {"image": images[:b]})
        assert got.shape == (b, 64, 64)
        assert np.abs(got - want[:b]).max() <= TOL
    back = export.describe(out)
    assert back == {k: v for k, v in meta.items() if k not in ("artefact", "bytes")}
    assert back["lens"] == {"mode": "baked", "spec": "unified:0.6"}
    assert back["inputs"] == [{"name": "image", "shape": ["B", 64, 64, 3], "dtype": "float32"}]
    assert back["image"]["fov_deg"] == 175.0 and back["output"]["units"] == "metres"
    assert back["onnx_opset"] == export.ONNX_OPSET and back["step"] == 1


@pytest.mark.slow
def test_onnx_of_a_baseline_gives_the_jax_depth(runs, tmp_path):
    out = tmp_path / "cnn.onnx"
    export.export_run(runs["cnn"], fmt="onnx", out=out, lens="unified:0.3")
    images = _images(2, seed=1)
    want = _jax_depth(runs["cnn"], images, np.full(2, 0.3, np.float32))
    assert np.abs(_ort(out, {"image": images}) - want).max() <= TOL


@pytest.mark.slow
def test_onnx_with_a_lens_input_serves_every_lens_of_the_family(runs, tmp_path):
    out = tmp_path / "small.onnx"
    meta = export.export_run(runs["small"], fmt="onnx", out=out, lens_input="unified")
    assert [i["name"] for i in meta["inputs"]] == ["image", "xi", "table"]
    xi = np.array([0.0, 0.45, 1.0], np.float32)  # three cameras in one batch
    images = _images(3, seed=2)
    table = lens_table(meta, UnifiedLens(xi))
    got = _ort(out, {"image": images, "xi": xi, "table": table})
    assert np.abs(got - _jax_depth(runs["small"], images, xi)).max() <= TOL


@pytest.mark.slow
def test_stablehlo_reloads_in_plain_jax_without_this_package(runs, tmp_path):
    out = tmp_path / "default.shlo"
    meta = export.export_run(runs["default"], fmt="stablehlo", out=out, lens_input="unified")
    xi = np.array([0.2, 0.9], np.float32)
    images = _images(2, seed=3)
    table = lens_table(meta, UnifiedLens(xi))
    np.savez(tmp_path / "inputs.npz", image=images, xi=xi, table=table)
    script = (
        "import sys; sys.modules['darswin_jax'] = None\n"  # importing the package would fail
        "import jax, numpy as np\n"
        f"exp = jax.export.deserialize(open({str(out)!r}, 'rb').read())\n"
        f"z = np.load({str(tmp_path / 'inputs.npz')!r})\n"
        f"np.save({str(tmp_path / 'depth.npy')!r}, np.asarray(exp.call(z['image'], z['xi'], z['table'])))\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, cwd=tmp_path)
    got = np.load(tmp_path / "depth.npy")
    assert np.abs(got - _jax_depth(runs["default"], images, xi)).max() <= TOL


@pytest.mark.slow
def test_predict_onnx_writes_what_predict_writes(runs, baked, tmp_path, capsys):
    out = baked[1]
    photo = tmp_path / "photo.png"
    rng = np.random.default_rng(4)
    cv2.imwrite(str(photo), rng.integers(0, 255, (90, 120, 3), dtype=np.uint8))
    assert (
        predict_main([str(photo), "--xi", "0.6", "--workdir", str(runs["default"]), "--out", str(tmp_path / "a")]) == 0
    )
    assert predict_main([str(photo), "--onnx", str(out), "--out", str(tmp_path / "b")]) == 0  # no --xi: baked
    a, b = np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy")
    assert a.shape == b.shape == (64, 64) and np.array_equal(a == 0, b == 0)
    assert np.abs(a - b).max() <= TOL
    assert (tmp_path / "b.png").is_file()
    capsys.readouterr()
    assert predict_main([str(photo), "--onnx", str(out), "--xi", "0.3"]) == 2
    assert capsys.readouterr().err.strip() == (
        f"predict.py: error: --xi 0.3: {out} is exported for the lens ξ = 0.6 only"
    )


@pytest.mark.slow
def test_an_unfinished_run_or_a_bad_request_is_a_one_line_error(tmp_path, capsys):
    run = _make_run(tmp_path / "run", "darswin-unet", "default", dict(SMALL), steps=300, saved=100)
    out = str(tmp_path / "m.onnx")

    def error(argv):
        assert export.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        return err

    assert "is not a finished run (its last checkpoint is short of its 300 steps)" in error(
        [str(run), "--format", "onnx", "--out", out, "--lens", "unified:0.6"]
    )
    done = str(_make_run(tmp_path / "done", "darswin-unet", "default", dict(SMALL)))
    assert "not a lens family with parameters" in error(
        [done, "--format", "onnx", "--out", out, "--lens-input", "fish"]
    )
    assert "that lens has no parameters; bake it in with --lens equidistant" in error(
        [done, "--format", "onnx", "--out", out, "--lens-input", "equidistant"]
    )
    assert "unknown lens 'fish:1'" in error([done, "--format", "onnx", "--out", out, "--lens", "fish:1"])
    assert f"folder {tmp_path / 'nowhere'} does not exist" in error(
        [done, "--format", "stablehlo", "--out", str(tmp_path / "nowhere" / "m"), "--lens", "unified:0.6"]
    )
    with pytest.raises(SystemExit):  # both lens options: argparse's own error
        export.main([done, "--format", "onnx", "--out", out, "--lens", "unified:0.6", "--lens-input", "unified"])
    assert "not allowed with argument" in capsys.readouterr().err
    pre = _make_run(tmp_path / "pre", "darswin-classifier", "default", dict(SMALL))
    assert "is a pre-training (classification) run" in error(
        [str(pre), "--format", "onnx", "--out", out, "--lens", "unified:0.6"]
    )
    assert not (tmp_path / "m.onnx").exists()
