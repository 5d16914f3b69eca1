"""Encoder pre-training: `pretrain.py` trains a classifier (`DarSwinClassifier`, or a baseline's: `--model`) on
distorted images of a classification set, and `train.py --init-from RUN` starts a depth model from its encoder
(docs/training.md#pre-training).

The published DarSwin-Unet encoders were pre-trained for classification on distorted tiny-ImageNet; the
loading is `models.io.init_from_pretrained`.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from collections.abc import Sequence

import jax

from darswin_jax.train.pretraining import PRETRAIN

__all__ = ["PRETRAIN", "pretrain_main", "pretrain_parser"]


# ---------------------------------------------------------------------------------------------------------------------
def pretrain_parser() -> argparse.ArgumentParser:
    from darswin_jax.data.bands import XI_BANDS
    from darswin_jax.models.config import CONFIGS
    from darswin_jax.models.io import CLASSIFIERS
    from darswin_jax.train.cli import non_negative_arg, positive_arg

    d = PRETRAIN
    p = argparse.ArgumentParser(
        prog="pretrain.py",
        description="Pre-train an encoder for classification on fisheye images of one ξ band (a classifier: the "
        "encoder, mean pool, linear head; DarSwin's by default, --model for a baseline's). --data is an image-folder "
        "dataset (one subfolder per class; each photo is seen as a pinhole view of --photo-fov-deg through the "
        "sampled lens); without it, "
        f"built-in procedural scenes labelled by room size ({d['panoramas']} scenes, {d['classes']} classes, none "
        "of them a scene of the depth data). Writes runs/<model>-<band>-<time> (runs/latest is left to "
        "depth runs); then train.py --init-from RUN starts a depth model from it.",
    )
    xi = p.add_mutually_exclusive_group()
    xi.add_argument("--xi-band", choices=list(XI_BANDS), help="ξ band of the distorted images")
    xi.add_argument("--xi-range", nargs=2, type=float, metavar=("LO", "HI"), help="a custom ξ range in [0, 1]")
    p.add_argument(
        "--model", default="darswin-classifier", choices=CLASSIFIERS,
        help="the classifier of the encoder to pre-train: darswin-classifier (DarSwin-Unet's, the default), "
        "swin-classifier (swin-unet's and swin-upernet's), swin-undis-classifier (on the partial cubemap: "
        "swin-undis-unet's and swin-undis-upernet's), dat-classifier (dat-upernet's), cnn-classifier (cnn-unet's)",
    )  # fmt: skip
    p.add_argument(
        "--config", default=None,
        help=f"model size (default {d['config']}; DarSwin: {', '.join(sorted(CONFIGS))}; a baseline: tiny, paper)",
    )  # fmt: skip
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
        help="override a model config field (the same encoder fields as the train.py run that will load it)",
    )  # fmt: skip
    p.add_argument("--data", default=None, help="image-folder dataset: DATA/<class>/<image> (default: built-in)")
    p.add_argument(
        "--photo-fov-deg", type=positive_arg(float), default=90.0,
        help="--data: horizontal field of view of the photos, degrees (default 90)",
    )  # fmt: skip
    p.add_argument("--panoramas", type=positive_arg(), default=d["panoramas"], help="built-in: scenes to generate")
    p.add_argument("--classes", type=positive_arg(), default=d["classes"], help="built-in: room-size classes (8)")
    p.add_argument(
        "--render-size", type=positive_arg(), default=512, help="fisheye render size before the resize to 64 (512)"
    )
    p.add_argument("--steps", type=positive_arg(), default=d["steps"], help=f"steps (default {d['steps']})")
    p.add_argument("--batch-size", type=positive_arg(), default=d["batch_size"], help=f"default {d['batch_size']}")
    p.add_argument("--optimizer", choices=("adamw", "sgd"), default=d["optimizer"])
    p.add_argument("--lr", type=positive_arg(float), default=d["lr"], help=f"base learning rate (default {d['lr']:g})")
    p.add_argument("--warmup-steps", type=non_negative_arg, default=None, help="warm-up (default 50, at most steps/10)")
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--augment", choices=("none", "flip", "published"), default=d["augment"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None, help="run folder (default runs/<model>-<band>-<UTC time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --workdir from its latest checkpoint")
    p.add_argument("--checkpoint-every", type=positive_arg(), default=100)
    p.add_argument("--keep", type=positive_arg(), default=3)
    p.add_argument("--log-every", type=positive_arg(), default=10)
    p.add_argument("--val-every", type=positive_arg(), default=100)
    p.add_argument(
        "--val-images", type=int, default=d["val_images"],
        help=f"held-out images for top-1 (default {d['val_images']}; 0: none)",
    )  # fmt: skip
    p.add_argument("--no-progress", action="store_true")
    return p


def pretrain_main(argv: Sequence[str] | None = None) -> int:
    from darswin_jax.train.cli import fail

    args = pretrain_parser().parse_args(argv)
    try:
        return _pretrain(args)
    except (ValueError, FileNotFoundError, FloatingPointError) as err:
        return fail("pretrain.py", err)


def _pretrain(args: argparse.Namespace) -> int:
    from darswin_jax.data import ImageFolderClasses, resolve_xi_range
    from darswin_jax.models.io import model_config
    from darswin_jax.train.cli import parse_overrides, train_exit_status
    from darswin_jax.train.loop import train
    from darswin_jax.train.run import RunConfig, default_workdir, load_run_config, resolve_workdir

    if args.resume:
        workdir = resolve_workdir(args.workdir)
        run = load_run_config(workdir)
        print(f"resuming {workdir} with its saved configuration (run.json)", flush=True)
        return train_exit_status(train(run, workdir, resume=True, progress=not args.no_progress))
    if args.xi_band is None and args.xi_range is None:
        raise ValueError("choose the ξ of the distorted images with --xi-band or --xi-range LO HI")
    xi_range = resolve_xi_range(args.xi_band, args.xi_range)
    if args.data is not None:
        classes = ImageFolderClasses(args.data, photo_fov_deg=args.photo_fov_deg)  # validates the folder now
        num_classes, data_options = classes.num_classes, {"photo_fov_deg": args.photo_fov_deg}
        loader_options = {"augment": args.augment, "random_yaw": False}  # the photo is in front of the camera
    else:
        num_classes = args.classes
        data_options = {"count": args.panoramas, "num_classes": args.classes}
        loader_options = {"augment": args.augment}
    loader_options["render_size"] = args.render_size
    config_name = args.config or PRETRAIN["config"]
    overrides = {**parse_overrides(args.overrides), "num_classes": int(num_classes)}
    model_config(args.model, config_name, overrides)  # validates before any work
    warmup = args.warmup_steps if args.warmup_steps is not None else min(PRETRAIN["warmup_steps"], args.steps // 10)
    if warmup >= args.steps:
        raise ValueError(f"--warmup-steps {warmup} must be smaller than the {args.steps} steps")
    if not (0.0 <= args.weight_decay < 1.0 and math.isfinite(args.weight_decay)):
        raise ValueError(f"--weight-decay must lie in [0, 1), got {args.weight_decay}")
    run = RunConfig(
        xi_range=xi_range,
        band=args.xi_band,
        model=args.model,
        config=config_name,
        overrides=overrides,
        data=str(pathlib.Path(args.data).resolve()) if args.data else None,
        steps=args.steps,
        batch_size=args.batch_size,
        seed=args.seed,
        base_lr=args.lr,
        optimizer=args.optimizer,
        warmup_steps=warmup,
        weight_decay=args.weight_decay,
        checkpoint_every=args.checkpoint_every,
        keep=args.keep,
        log_every=args.log_every,
        val_every=args.val_every,
        val_images=args.val_images,
        data_options=data_options,
        loader_options=loader_options,
    )
    workdir = pathlib.Path(args.workdir) if args.workdir else default_workdir(run.model, args.xi_band, xi_range, None)
    summary = train(run, workdir, progress=not args.no_progress)
    if summary["step"] >= summary["steps"] and jax.process_index() == 0:  # runs/latest stays the last depth run
        print(f"start a depth model from it: python train.py --xi-band ... --init-from {workdir}", flush=True)
    return train_exit_status(summary)


if __name__ == "__main__":
    sys.exit(pretrain_main())
