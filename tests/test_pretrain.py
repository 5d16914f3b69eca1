"""Encoder pre-training: the classification sources, labelled batches, pretrain.py, and train.py --init-from."""

import csv
import math

import cv2
import numpy as np
import pytest
from flax import nnx

from darswin_jax import data
from darswin_jax.data.classes import ImageFolderClasses, photo_panorama, room_size_class
from darswin_jax.models import DarSwinUnet, get_config
from darswin_jax.models.io import check_init_run, init_from_pretrained, load_run
from darswin_jax.rundir import load_run_config
from darswin_jax.train.cli import pretrain_main, train_main

SMALL = ["--set", "depths=2,2", "--set", "num_heads=1,1"]  # two stages: the same code paths, less compile time


def _folder(root, classes=("cat", "dog"), per_class=6, size=(24, 32)):
    rng = np.random.default_rng(0)
    for c, name in enumerate(classes):
        (root / name).mkdir(parents=True)
        for i in range(per_class):
            img = np.full((*size, 3), 40 + 150 * c, np.uint8) + rng.integers(0, 20, (*size, 3), dtype=np.uint8)
            cv2.imwrite(str(root / name / f"{i:02d}.png"), img)
    return root


def test_photo_panorama_puts_the_photo_in_front_and_black_elsewhere():
    photo = np.zeros((20, 40, 3), np.uint8)
    photo[:, :20] = (255, 0, 0)  # left half red
    photo[:, 20:] = (0, 0, 255)  # right half blue
    pano = photo_panorama(photo, fov_deg=90.0, height=64)
    h, w = pano.shape[:2]
    lon = np.pi * (2 * (np.arange(w) + 0.5) / w - 1)  # atan2(x, −z): 0 straight ahead, > 0 to the right
    row = h // 2  # the horizon
    right = np.flatnonzero((lon > np.radians(5)) & (lon < np.radians(40)))
    left = np.flatnonzero((lon < -np.radians(5)) & (lon > -np.radians(40)))
    outside = np.flatnonzero(np.abs(lon) > np.radians(50))
    assert (pano[row, right] == (0, 0, 255)).all() and (pano[row, left] == (255, 0, 0)).all()
    assert (pano[row, outside] == 0).all() and (pano[:4] == 0).all()  # behind, and straight up
    # Vertical extent: the photo is 20 px high at f = 20 px, so it reaches atan(10/20) = 26.6° above the horizon.
    polar = np.pi * (np.arange(h) + 0.5) / h
    elev = np.degrees(np.pi / 2 - polar)
    col = np.argmin(np.abs(lon - np.radians(10)))
    lit = elev[pano[:, col].any(-1)]
    assert abs(lit.max() - math.degrees(math.atan(10 / (20 / math.cos(np.radians(10)))))) < 3.0
    with pytest.raises(ValueError, match="photo_fov_deg"):
        photo_panorama(photo, fov_deg=180.0)


def test_room_size_class_bins_log_area():
    assert room_size_class((0, 0, 0), (2.5, 3, 2.5), 8) == 0
    assert room_size_class((0, 0, 0), (12, 3, 12), 8) == 7
    # The middle of log area (area = 30 m²) is the edge between bins 3 and 4 of 8.
    mid = math.sqrt(6.25 * 144)
    assert room_size_class((0, 0, 0), (math.sqrt(mid) * 1.01, 3, math.sqrt(mid)), 8) == 4
    assert room_size_class((0, 0, 0), (math.sqrt(mid) * 0.99, 3, math.sqrt(mid)), 8) == 3


def test_image_folder_classes_labels_splits_and_errors(tmp_path):
    src = ImageFolderClasses(_folder(tmp_path / "ds"))
    assert src.class_names == ["cat", "dog"] and src.num_classes == 2 and len(src) == 12
    assert list(src.labels) == [0] * 6 + [1] * 6
    assert all(n.startswith(("cat/", "dog/")) for n in src.names)
    train, test = src.split_indices("train"), src.split_indices("test")
    assert len(test) == 2 and sorted([*train, *test]) == list(range(12))
    rgb, depth = src.load(7)
    assert rgb.shape == (256, 512, 3) and rgb.dtype == np.uint8 and not depth.any()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ImageFolderClasses(tmp_path / "nowhere")
    (tmp_path / "one" / "a").mkdir(parents=True)
    with pytest.raises(ValueError, match="one subfolder per class"):
        ImageFolderClasses(tmp_path / "one")
    (tmp_path / "one" / "b").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        ImageFolderClasses(tmp_path / "one")


def test_loader_batches_carry_the_labels_of_their_images(tmp_path):
    src = ImageFolderClasses(_folder(tmp_path / "ds"))
    loader = data.Loader(src, split="train", batch_size=5, xi_range=(0.5, 0.7), render_size=64, random_yaw=False)
    order = loader.epoch_order(0)
    batch = next(iter(loader))
    loader.close()
    assert batch["label"].dtype == np.int32
    assert list(batch["label"]) == [src.labels[i] for i in order[:5]]
    assert batch["image"].shape == (5, 64, 64, 3) and not batch["mask"].any()


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    ds = _folder(root / "ds")
    run = root / "pt"
    argv = ["--xi-band", "medium", "--data", str(ds), "--steps", "4", "--batch-size", "4", "--render-size", "64",
            "--val-every", "2", "--val-images", "2", "--log-every", "1", "--workdir", str(run), "--no-progress",
            *SMALL]  # fmt: skip
    assert pretrain_main(argv) == 0
    return root, run


def test_pretrain_writes_a_classifier_run_with_top1(pretrained):
    import json

    _, run = pretrained
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]
    tops = [r["val_top1"] for r in rows if "val_top1" in r]
    assert len(tops) == 2 and all(t in (0.0, 0.5, 1.0) for t in tops)  # 2 held-out images
    model, config, cfg_run, step = load_run(run)
    assert cfg_run.model == "darswin-classifier" and config.num_classes == 2 and step == 4
    with open(run / "metrics.csv") as f:
        table = list(csv.DictReader(f))
    assert [float(r["val_top1"]) for r in table if r["val_top1"]] == tops


def test_a_stopped_pretraining_names_pretrain_py_to_resume_it(pretrained, tmp_path, capsys):
    import os
    import signal

    from darswin_jax.rundir import load_run_config
    from darswin_jax.train.loop import train

    _, run = pretrained
    workdir = tmp_path / "stopped"

    def sigterm_at_2(step, loss):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # the real handler: checkpoint, then a clean return

    summary = train(load_run_config(run), workdir, on_step=sigterm_at_2, progress=False)
    assert summary["interrupted"] and summary["step"] == 2
    advice = f"python pretrain.py --resume --workdir {workdir}"
    assert advice in capsys.readouterr().out
    assert pretrain_main(advice.split()[2:] + ["--no-progress"]) == 0  # the advice, as given, finishes it
    assert load_run(workdir)[3] == 4


def test_init_from_loads_the_pretrained_encoder_and_mirrors_it_into_the_decoder(pretrained):
    _, run = pretrained
    classifier, config, _, _ = load_run(run)
    unet_config = get_config("tiny", depths=(2, 2), num_heads=(1, 1), head_kernel=1, unproject="cell")
    unet = DarSwinUnet(unet_config, rngs=nnx.Rngs(5))
    fresh_head = nnx.state(unet.head, nnx.Param)
    fresh_head = {str(k): np.asarray(v) for k, v in nnx.to_flat_state(fresh_head)}
    message = init_from_pretrained(unet, "darswin-unet", run)
    assert "mirrored" in message

    def flat(module):
        return {str(k): np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}

    want, got = flat(classifier.encoder), flat(unet.encoder)
    assert want.keys() == got.keys() and all(np.array_equal(want[k], got[k]) for k in want)
    norm_want, norm_got = flat(classifier.norm), flat(unet.norm)
    assert norm_want.keys() == norm_got.keys() and all(np.array_equal(norm_want[k], norm_got[k]) for k in norm_want)
    # The one decoder stage (2 stages) works at encoder stage 0's geometry and holds its weights.
    enc0, dec = flat(classifier.encoder.stages[0]), flat(unet.decoder_stages[0])
    assert enc0.keys() == dec.keys() and all(np.array_equal(enc0[k], dec[k]) for k in enc0)
    head = flat(unet.head)
    assert all(np.array_equal(head[k], fresh_head[k]) for k in head)  # the head keeps its own initialisation

    other = DarSwinUnet(get_config("tiny", depths=(2, 2), num_heads=(1, 1), embed_dim=8), rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="embed_dim: 16 there, 8 here"):
        init_from_pretrained(other, "darswin-unet", run)


def test_train_init_from_cli(pretrained, run_cli, monkeypatch):
    root, run = pretrained
    monkeypatch.setenv("DARSWIN_CACHE", str(root / "cache"))
    # pos_conv off: the fixture's pre-training has none (with it on, the default, the encoders would not match)
    base = ["--xi-band", "medium", "--steps", "1", "--batch-size", "2", "--panoramas", "6", "--render-size", "64",
            "--val-images", "0", "--no-progress", *SMALL, "--set", "pos_conv=false"]  # fmt: skip
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d1"), "--init-from", str(root / "nowhere")])
    assert code == 2 and "does not exist" in err
    code, err = run_cli(
        train_main, [*base, "--workdir", str(root / "d2"), "--init-from", str(run), "--set", "embed_dim=8"]
    )
    assert code == 2 and "embed_dim" in err
    code, _ = run_cli(train_main, [*base, "--workdir", str(root / "d3"), "--init-from", str(run)])
    assert code == 0
    # A depth run starts another run of its model (fine-tuning), on other scenes here, and no other model.
    code, _ = run_cli(train_main, [*base, "--workdir", str(root / "d4"), "--init-from", str(root / "d3"),
                                   "--scene-seed", "1"])  # fmt: skip
    assert code == 0
    assert load_run_config(root / "d4").data_options == {"count": 6, "seed": 1}
    assert load_run_config(root / "d3").data_options == {"count": 6}  # seed 0 is written as before the option
    with pytest.raises(ValueError, match="that depth run trained 'darswin-unet'"):
        check_init_run("cnn-unet", root / "d3")
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d6"), "--init-from", str(root / "d3"),
                                     "--set", "head_kernel=3"])  # fmt: skip
    assert code == 2 and "model config differs" in err and "head_kernel: 1 there, 3 here" in err
    code, err = run_cli(train_main, [*base, "--workdir", str(root / "d7"), "--data", str(root / "ds"),
                                     "--scene-seed", "1"])  # fmt: skip
    assert code == 2 and "do not apply with --data" in err


def test_init_from_a_depth_run_loads_every_weight(tmp_path):
    from darswin_jax.models.io import build_model

    argv = ["--xi-band", "medium", "--steps", "2", "--batch-size", "2", "--panoramas", "6", "--render-size", "64",
            "--val-images", "0", "--no-progress", "--init-from", "none", *SMALL]  # fmt: skip
    assert train_main([*argv, "--workdir", str(tmp_path / "a")]) == 0
    trained = load_run(tmp_path / "a")[0]
    fresh, _ = build_model("darswin-unet", "tiny", load_run_config(tmp_path / "a").overrides, seed=7)
    weights = nnx.Any(nnx.Param, nnx.BatchStat)

    def flat(module):
        return {str(k): np.asarray(v) for k, v in nnx.to_flat_state(nnx.state(module, weights))}

    before = flat(fresh)
    message = init_from_pretrained(fresh, "darswin-unet", tmp_path / "a")
    want, got = flat(trained), flat(fresh)
    assert "the whole model" in message and f"{sum(v.size for v in want.values()):,} values" in message
    assert want.keys() == got.keys() and all(np.array_equal(want[k], got[k]) for k in want)
    assert any(not np.array_equal(before[k], got[k]) for k in got)  # it did change the fresh model


def test_evaluate_and_predict_refuse_a_pretraining_run(pretrained, run_cli, tmp_path):
    from darswin_jax.train.cli import evaluate_main, predict_main

    _, run = pretrained
    code, err = run_cli(evaluate_main, ["--workdir", str(run), "--xi", "0.6", "--no-progress"])
    assert code == 2 and "pre-training (classification) run" in err
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), np.zeros((32, 32, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo), "--xi", "0.6", "--workdir", str(run)])
    assert code == 2 and "pre-training (classification) run" in err


def test_train_default_runs_the_cached_pre_training_first(tmp_path, monkeypatch, capsys):
    """The real chain: `train.py --xi-band medium` pre-trains (into the cache), then trains depth from it; a second
    run reuses the cached pre-training as it is."""
    import dataclasses

    from darswin_jax.rundir import load_run_config
    from darswin_jax.train import pretraining

    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    small = dataclasses.replace(pretraining.PRETRAIN, panoramas=8, val_images=2, batch_size=4)  # a minute's worth
    monkeypatch.setattr(pretraining, "PRETRAIN", small)
    base = ["--xi-band", "medium", "--steps", "1", "--batch-size", "2", "--panoramas", "6", "--render-size", "64",
            "--val-images", "0", "--no-progress", "--pretrain-steps", "2", *SMALL]  # fmt: skip
    assert train_main([*base, "--workdir", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    (pre_dir,) = [p for p in (tmp_path / "cache" / "pretrain").iterdir() if p.is_dir()]
    classifier_run = load_run_config(pre_dir)
    assert classifier_run.model == "darswin-classifier" and classifier_run.steps == 2
    assert classifier_run.loader_options["render_size"] == 64 and classifier_run.overrides["depths"] == [2, 2]
    assert sorted(p.name for p in (pre_dir / "checkpoints").iterdir()) == ["2"]
    assert load_run_config(tmp_path / "a").init_from == str(pre_dir)
    assert f"initialised from pre-training run {pre_dir} (step 2)" in out
    stamp = (pre_dir / "checkpoints" / "2").stat().st_mtime_ns
    assert train_main([*base, "--workdir", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "(cached)" in out and "pre-training the encoder first" not in out
    assert (pre_dir / "checkpoints" / "2").stat().st_mtime_ns == stamp
    assert load_run_config(tmp_path / "b").init_from == str(pre_dir)
