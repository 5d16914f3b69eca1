"""Command-line parsing of train.py, pretrain.py, evaluate.py and predict.py (the scripts only call these `main`s).

The training CLIs parse their flags into a named recipe (`train.recipes`) and a `RunConfig`; nothing else."""

from __future__ import annotations

import argparse
import ast
import math
import pathlib
import sys
import types
import typing
from collections.abc import Sequence
from typing import Any

from darswin_jax import lens, lens_text
from darswin_jax.data.procedural import DEFAULT_STYLE, PANORAMAS, SCENE_STYLES, TRAIN_STYLES
from darswin_jax.sampling import SPACINGS
from darswin_jax.train.optim import OPTIMIZERS
from darswin_jax.train.recipes import LENS, LENS_QUICK, PAPER, PRETRAIN, QUICK, Recipe, recipe_for

__all__ = [
    "evaluate_main",
    "fail",
    "model_overrides",
    "non_negative_arg",
    "parse_overrides",
    "positive_arg",
    "predict_main",
    "pretrain_main",
    "pretrain_parser",
    "train_exit_status",
    "train_main",
]

BANDS = ("very-low", "low", "medium", "high")
CONFIG_NAMES = ("default", "tiny", "small", "paper")
AUGMENTS = ("published", "flip", "none", "flip-crescent", "flip-noise")


def _value(text: str) -> Any:
    """'16' → 16, '0.1' → 0.1, 'true' → True, '2,2,2,2' or '[2,2,2,2]' → (2, 2, 2, 2), else the string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        v = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if "," in text:
            return tuple(_value(part) for part in text.split(",") if part.strip())
        return text
    return tuple(v) if isinstance(v, list) else v


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """['embed_dim=16', 'depths=2,2,2,2'] → {'embed_dim': 16, 'depths': (2, 2, 2, 2)} (ValueError on bad items)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"--set expects FIELD=VALUE (e.g. embed_dim=16 or depths=2,2,2,2), got {item!r}")
        out[key.strip()] = _value(value.strip())
    return out


def _fits(value: Any, hint: Any) -> tuple[bool, Any]:
    """(whether `value`, as --set parsed it, is of the config field type `hint`, the value to use: a lone number
    for a tuple of numbers is a 1-tuple). Types this check does not know pass, for the config to validate."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        for h in args:
            ok, v = _fits(value, h)
            if ok:
                return ok, v
        return False, value
    if hint is type(None):
        return value is None, value
    if hint is bool:
        return isinstance(value, bool), value
    if hint in (int, float):
        ok = isinstance(value, int if hint is int else (int, float)) and not isinstance(value, bool)
        return ok, value
    if hint is str:
        return isinstance(value, str), value
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            items = value if isinstance(value, tuple) else (value,)
            return all(_fits(v, args[0])[0] for v in items), items
        ok = isinstance(value, tuple) and len(value) == len(args)
        return ok and all(_fits(v, a)[0] for v, a in zip(value, args, strict=True)), value
    return True, value


def _describe(hint: Any) -> str:
    """A config field type in words: "integers", "2 integers", "a number", "true or false", ..."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {int: "integers", float: "numbers"}.get(args[0], "values")
        return f"{len(args)} " + {int: "integers", float: "numbers"}.get(args[0], "values")
    names = {type(None): "none", bool: "true or false", int: "an integer", float: "a number", str: "a word"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def _shown(value: Any) -> str:
    """A config value as --set writes it."""
    if isinstance(value, tuple):
        return ",".join(_shown(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def model_overrides(items: Sequence[str], model: str, config_name: str) -> dict[str, Any]:
    """`parse_overrides` of --set items, each checked against the type of its field in the model's config: a
    ValueError names the item, the type and an example (the config's own value), e.g. "--set depths=abc: depths
    takes integers, e.g. depths=2,2,2,2". Unknown fields and values out of range are left to the config."""
    from darswin_jax.models.io import model_config

    out = parse_overrides(items)
    base = model_config(model, config_name, {})
    hints = typing.get_type_hints(type(base))
    for item in items:
        key, _, raw = (part.strip() for part in item.partition("="))
        if key not in hints:
            continue
        ok, value = _fits(_value(raw), hints[key])  # each item on its own: a later one may set the field again
        out[key] = value if ok else out[key]
        if not ok:
            default = getattr(base, key)
            example = "" if default is None else f", e.g. {key}={_shown(default)}"
            raise ValueError(f"--set {key}={raw}: {key} takes {_describe(hints[key])}{example}")
    return out


def positive_arg(kind: type = int):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return v

    return parse


def non_negative_arg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an int, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative int, got {text!r}")
    return v


def fail(prog: str, err: BaseException) -> int:
    print(f"{prog}: error: {err}", file=sys.stderr)
    return 2


def train_exit_status(summary: dict[str, Any]) -> int:
    """train.py's exit status for a training summary: 0 when the run reached its last step; when it stopped
    before (a signal; its checkpoint resumes it), 128 + the signal's number as a shell reports it (130 for Ctrl-C,
    143 for SIGTERM), or 1 without a signal."""
    if summary["step"] >= summary["steps"] and not summary["interrupted"]:
        return 0
    return 128 + int(summary["signal"]) if summary.get("signal") else 1


# ---------------------------------------------------------------------------------------------------------------------
# The flags train.py and pretrain.py share, and their one assembly into RunConfig fields.


def _add_run_arguments(p: argparse.ArgumentParser, *, recipe: Recipe | Any, val_images: int) -> None:
    """The model, optimisation, run-folder and logging flags of a training CLI (defaults None: the recipe's)."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a model config field, e.g. --set embed_dim=32 --set depths=2,2,2,2 (the fields of the "
        "--model's config, docs/model.md)",
    )
    p.add_argument(
        "--render-size",
        type=positive_arg(),
        default=None,
        help="fisheye render size before the resize to the model's input (default 512, as published; 256 for "
        "--task lens)",
    )
    p.add_argument(
        "--batch-size", type=positive_arg(), default=None, help=f"global batch size (default {recipe.batch_size})"
    )
    p.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        default=None,
        help=f"adamw (optax.adamw, decoupled weight decay) or sgd (the published SGD, momentum 0.9, weight decay "
        f"added to the gradient); default {recipe.optimizer}",
    )
    p.add_argument("--lr", type=positive_arg(float), default=None, help=f"base learning rate (default {recipe.lr:g})")
    p.add_argument(
        "--warmup-steps",
        type=non_negative_arg,
        default=None,
        help=f"linear warm-up steps before the poly decay (default {recipe.warmup_steps}, at most a tenth of --steps)",
    )
    p.add_argument("--weight-decay", type=float, default=None, help="weight decay (default 1e-4, the published value)")
    p.add_argument(
        "--augment", choices=AUGMENTS, default=None, help=f"training augmentation (default {recipe.augment})"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None, help="run folder (default runs/<model>-<band>-<UTC time>)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --workdir (default runs/latest) from its latest checkpoint to its own last step, "
        "with its saved configuration and learning-rate schedule (a resumed run equals an uninterrupted one)",
    )
    p.add_argument(
        "--extend-to",
        type=positive_arg(),
        default=None,
        metavar="N",
        help="with --resume: lengthen the run to N steps; its learning-rate decay is refitted to N from the "
        "checkpoint's step on (said in the log and recorded in run.json's schedule_changes)",
    )
    p.add_argument("--checkpoint-every", type=positive_arg(), default=100, help="steps between checkpoints (100)")
    p.add_argument("--keep", type=positive_arg(), default=3, help="checkpoints kept (default 3)")
    p.add_argument("--log-every", type=positive_arg(), default=10, help="steps between log rows (default 10)")
    p.add_argument("--val-every", type=positive_arg(), default=100, help="steps between validations (default 100)")
    p.add_argument(
        "--val-images",
        type=int,
        default=None,
        help=f"held-out validation images (default {val_images}; 0: none)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_fields(args: argparse.Namespace, recipe: Recipe | Any, *, epochs: int | None = None) -> dict[str, Any]:
    """The RunConfig fields of the shared flags over `recipe` (ValueError naming a bad value)."""
    steps = args.steps if args.steps is not None else recipe.steps
    warmup = args.warmup_steps
    if warmup is None:  # at most a tenth of the run (short test runs get none)
        warmup = recipe.warmup_steps if epochs is not None else min(recipe.warmup_steps, steps // 10)
    if args.weight_decay is not None and not (0.0 <= args.weight_decay < 1.0 and math.isfinite(args.weight_decay)):
        raise ValueError(f"--weight-decay must lie in [0, 1), got {args.weight_decay}")
    if epochs is None and warmup >= steps:
        raise ValueError(f"--warmup-steps {warmup} must be smaller than the {steps} training steps")
    fields = dict(
        steps=steps,
        batch_size=args.batch_size if args.batch_size is not None else recipe.batch_size,
        seed=args.seed,
        base_lr=args.lr if args.lr is not None else recipe.lr,
        optimizer=args.optimizer if args.optimizer is not None else recipe.optimizer,
        warmup_steps=warmup,
        checkpoint_every=args.checkpoint_every,
        keep=args.keep,
        log_every=args.log_every,
        val_every=args.val_every,
        val_images=args.val_images if args.val_images is not None else getattr(recipe, "val_images", 16),
    )
    if args.weight_decay is not None:
        fields["weight_decay"] = args.weight_decay
    return fields


def _augment(args: argparse.Namespace, recipe: Recipe | Any) -> str:
    return args.augment if args.augment is not None else recipe.augment


def _resume(args: argparse.Namespace, prog: str) -> int:
    """--resume: the run in --workdir (default runs/latest) continued with its run.json to its own last step, or
    lengthened with --extend-to; its folder locked first, its latest checkpoint's checksums checked before any
    work."""
    import jax

    from darswin_jax.checkpoint import CheckpointDamaged, latest_checkpoint_step
    from darswin_jax.models.io import model_task
    from darswin_jax.rundir import checkpoint_dir, load_run_config, resolve_workdir, run_lock
    from darswin_jax.train.loop import train

    workdir = resolve_workdir(args.workdir)
    with run_lock(workdir, enabled=jax.process_index() == 0):
        run = load_run_config(workdir)
        length = "--steps" if args.steps is not None else "--epochs" if getattr(args, "epochs", None) else None
        if length is not None and (length == "--epochs" or args.steps != run.steps):
            value = args.steps if length == "--steps" else args.epochs
            raise ValueError(
                f"--resume continues {workdir} to its own {run.steps} steps (run.json); {length} {value} would change "
                "its length and learning-rate schedule: leave it out, or lengthen the run with --extend-to N"
            )
        have = latest_checkpoint_step(checkpoint_dir(workdir))
        if args.extend_to is None and have is not None and have >= run.steps:
            print(f"{workdir} is complete (step {have} of {run.steps}): nothing to resume; --extend-to N lengthens it")
            return 0
        _check_resumable(workdir, prog)
        print(f"resuming {workdir} with its saved configuration (run.json)", flush=True)
        try:
            summary = train(run, workdir, resume=True, extend_to=args.extend_to, progress=not args.no_progress)
        except CheckpointDamaged as err:  # a step saved without checksums, whose damage orbax found
            raise _resume_advice(workdir, prog, [err]) from None
    if model_task(run.model) == "lens":
        _finish_lens_run(workdir, summary)
    return train_exit_status(summary)


def _check_resumable(workdir: pathlib.Path, prog: str) -> None:
    """Before any work: CheckpointDamaged, saying how to go on, when the latest checkpoint's files differ from their
    checksums."""
    from darswin_jax.checkpoint import CheckpointDamaged, Checkpointer
    from darswin_jax.rundir import checkpoint_dir

    if not checkpoint_dir(workdir).is_dir():
        return  # train() says there is nothing to resume
    damaged = []
    with Checkpointer(checkpoint_dir(workdir), read_only=True) as ck:
        for step in reversed(ck.all_steps()):
            try:
                ck.verify(step)
            except CheckpointDamaged as err:
                damaged.append(err)
                continue
            break
    if damaged:
        raise _resume_advice(workdir, prog, damaged)


def _resume_advice(workdir: pathlib.Path, prog: str, damaged: list) -> Exception:
    """The newest damaged step's CheckpointDamaged, saying how to continue from the newest step older than all of
    `damaged`: move them out of checkpoints/ (kept for a look, not deleted), then resume as usual."""
    from darswin_jax.checkpoint import CheckpointDamaged
    from darswin_jax.rundir import checkpoint_dir

    ckdir = checkpoint_dir(workdir)
    oldest = min(d.step for d in damaged)
    steps = sorted(int(p.name) for p in ckdir.iterdir() if p.is_dir() and p.name.isdigit())
    moves = " && ".join(f"mv {ckdir / str(s)} {workdir / f'damaged-step-{s}'}" for s in steps if s >= oldest)
    older = [s for s in steps if s < oldest]
    if older:
        advice = f"to continue from step {older[-1]}: {moves} && python {prog} --resume --workdir {workdir}"
    else:
        advice = "no older checkpoint is left: train the run again into a new --workdir"
    return CheckpointDamaged(damaged[0].directory, damaged[0].step, f"{damaged[0].reason}; {advice}")


# ---------------------------------------------------------------------------------------------------------------------
def train_parser() -> argparse.ArgumentParser:
    from darswin_jax.train.recipes import DEFAULT

    p = argparse.ArgumentParser(
        prog="train.py",
        description="Train DarSwin-Unet (or a baseline: --model) for depth on fisheye images of one ξ band. With only "
        f"--xi-band it trains the shipped `{DEFAULT.config}` model on built-in procedural scenes in about 20 minutes "
        f"on a 2-core CPU: first a {PRETRAIN.steps}-step pre-training of its encoder (cached for later runs), then "
        f"{DEFAULT.steps} {DEFAULT.optimizer} depth steps of batch {DEFAULT.batch_size} (the recipe "
        "darswin_jax.train.recipes.DEFAULT; --quick for a pipeline check in a few minutes), writing "
        "runs/<model>-<band>-<time> (runs/latest points at it); --config paper is the published model and recipe.",
    )
    xi = p.add_mutually_exclusive_group()
    xi.add_argument(
        "--xi-band",
        choices=BANDS,
        help="training ξ band (docs/reference.md#data): very-low [0, 0.05], low [0.2, 0.35], medium [0.5, 0.7], "
        "high [0.85, 1]",
    )
    xi.add_argument("--xi-range", nargs=2, type=float, metavar=("LO", "HI"), help="a custom ξ range in [0, 1]")
    xi.add_argument(
        "--lens-family",
        metavar="FAMILY[:P,...]",
        help="train on a lens family instead of a ξ band: each parameter a value or a range LO..HI, drawn "
        "uniformly per sample, e.g. kb:-0.02..0.02,0..0.01,0,0 or equisolid (docs/lenses.md#training); "
        "unified:LO..HI is --xi-range LO HI",
    )
    p.add_argument(
        "--task",
        choices=("depth", "lens"),
        default="depth",
        help="depth (default): a depth model; lens: the lens estimator that reads the lens off the image (plumb-line "
        "and ring features of a 256-px fisheye and an MLP, "
        f"the recipe darswin_jax.train.recipes.LENS: {LENS.steps} steps (--quick: {LENS_QUICK.steps}) on built-in "
        f"{LENS.scenes} scenes through unified lenses ξ 0-3, equidistant, equisolid and Kannala-Brandt ones; about "
        "9 min on a 2-core CPU; runs/latest-lens points at it; predict.py --lens auto uses it; "
        "docs/lenses.md#without-a-calibration-the-lens-estimator)",
    )
    p.add_argument(
        "--model",
        default=None,
        help="model name: darswin-unet (default) or a baseline of docs/model.md#baselines: cnn-unet, swin-unet, "
        "swin-undis-unet, swin-upernet, swin-undis-upernet, dat-upernet (each with a tiny and a paper config)",
    )
    p.add_argument(
        "--config",
        default=None,
        choices=CONFIG_NAMES,
        help=f"model configuration (default {DEFAULT.config}: the shipped model, tiny's size with a per-pixel head, "
        "polar-cell unprojection and a token-grid convolution per stage; tiny, small: plain sizes trained with the "
        "same recipe; paper: the published 84 M-parameter model and recipe; the baselines have tiny and paper)",
    )
    p.add_argument(
        "--spacing",
        choices=SPACINGS,
        default=None,
        help="where the sample rings sit (the model config's spacing, recorded in run.json): g (the published "
        "g(θ), the default), theta (uniform in θ) or tan (uniform in tan θ)",
    )
    p.add_argument(
        "--data",
        action="append",
        default=None,
        metavar="FOLDER",
        help="panorama folder, or a native fisheye folder (images/, depth/, calib.* or calib/: each image through its "
        "own camera and lens, no --xi-band), repeatable for several fisheye folders (several cameras) trained together "
        "(default: built-in procedural scenes; docs/data.md)",
    )
    p.add_argument(
        "--panoramas", type=positive_arg(), default=None, help=f"procedural scenes to generate (default {PANORAMAS})"
    )
    p.add_argument(
        "--scenes",
        choices=TRAIN_STYLES,
        default=None,
        help=f"style of the built-in scenes (default {DEFAULT_STYLE}, {LENS.scenes} for --task lens; classic: one-box "
        "rooms; random: randomised rooms, "
        "textures, lighting and camera pose; random-point, random-level: random with one factor changed; "
        "docs/data.md#built-in-scenes)",
    )
    p.add_argument(
        "--scene-seed",
        type=int,
        default=None,
        help="seed of the built-in procedural scenes (default 0, the depth data every result here uses; the built-in "
        "pre-training's scenes are seed 1, so a depth run on them shares no scene with the seed-0 test panoramas); "
        "evaluate.py scores a run on the test split of its own scenes",
    )
    length = p.add_mutually_exclusive_group()
    length.add_argument(
        "--steps",
        type=positive_arg(),
        help=f"training steps (default {DEFAULT.steps}; {PAPER.steps} for --config paper)",
    )
    length.add_argument("--epochs", type=positive_arg(), help="training epochs over the training split")
    _add_run_arguments(p, recipe=DEFAULT, val_images=16)
    p.add_argument(
        "--silog-lambda",
        type=float,
        default=None,
        help="λ of the scale-invariant training loss in [0, 1] (default: the published 0.85; the metrics always "
        "use that)",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="auto|none|RUN",
        help="start from the encoder of a pre-training run (pretrain.py), also mirrored into the decoder's Swin "
        "stages as the published model was initialised; its encoder config must equal this run's. auto (the "
        "default for darswin-unet's CPU configs on the built-in scenes and a ξ band or range): the built-in "
        "pre-training of this encoder, band and seed, run first and kept under $DARSWIN_CACHE/pretrain for later "
        "runs (--pretrain-steps; about 5 min with its scenes for the default model on a 2-core CPU); a baseline "
        "pre-trains its own encoder with the same recipe when asked (--init-from auto); none: from scratch (the "
        "default for --config paper and the baselines); a finished depth run of the same --model and config: every "
        "weight of it (fine-tuning, e.g. on other scenes or another band)",
    )
    p.add_argument(
        "--pretrain-steps",
        type=positive_arg(),
        default=None,
        help=f"length of the --init-from auto pre-training (default {PRETRAIN.steps})",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a pipeline check in a few minutes: {QUICK.steps} steps and no pre-training (unless --steps or "
        "--init-from say otherwise)",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (multi-host; Slurm/MPI auto-detected)",
    )
    return p


def train_main(argv: Sequence[str] | None = None) -> int:
    from darswin_jax.rundir import RunFolderBusy

    args = train_parser().parse_args(argv)
    try:
        return _train(args)
    except (ValueError, FileNotFoundError, FloatingPointError, RunFolderBusy) as err:
        return fail("train.py", err)


def _train(args: argparse.Namespace) -> int:
    import jax

    from darswin_jax._writable import check_writable
    from darswin_jax.data.common import cache_dir
    from darswin_jax.models.io import MODELS
    from darswin_jax.rundir import RunConfig, default_workdir, point_latest, resolve_workdir, run_lock
    from darswin_jax.train.loop import check_workdir, train
    from darswin_jax.train.pretraining import cached_pretraining

    if args.distributed:
        jax.distributed.initialize()
    if args.resume:
        return _resume(args, "train.py")
    if args.extend_to is not None:
        raise ValueError(
            "--extend-to lengthens a run being resumed: use it with --resume (or set --steps of a new run)"
        )
    if args.task == "lens":
        return _train_lens(args)
    args.model = args.model or "darswin-unet"

    from darswin_jax.data import LensFamily, resolve_xi_range
    from darswin_jax.models.io import model_config

    native = _native_data(args.data)
    if native:
        given = next((f for f, v in (("--xi-band", args.xi_band), ("--xi-range", args.xi_range),
                                     ("--lens-family", args.lens_family)) if v is not None), None)  # fmt: skip
        if given is not None:
            raise ValueError(
                f"{given}: the --data fisheye folder's images come through their own cameras, each with its own lens; "
                "leave it out"
            )
    elif args.xi_band is None and args.xi_range is None and args.lens_family is None:
        raise ValueError(
            "choose the training ξ with --xi-band {very-low,low,medium,high} or --xi-range LO HI "
            "(or a lens family with --lens-family)"
        )
    family = None
    if args.lens_family is not None:
        family = LensFamily.from_spec(args.lens_family)
        family.check()  # the fold of any lens of the box, before any work
        if family.family == "unified":  # the ξ path itself: the same run, loader and files as --xi-range
            args.xi_range, family = family.ranges[0], None
    xi_range = None if family is not None or native else resolve_xi_range(args.xi_band, args.xi_range)
    if args.model not in MODELS:  # before the data is opened (which may render the built-in scenes)
        raise ValueError(f"unknown model {args.model!r}; choose one of {sorted(MODELS)}")
    recipe = recipe_for(args.model, args.config, quick=args.quick)
    overrides = model_overrides(args.overrides, args.model, recipe.config)
    if args.spacing is not None:
        if overrides.get("spacing", args.spacing) != args.spacing:
            raise ValueError(f"--spacing {args.spacing} contradicts --set spacing={overrides['spacing']}")
        overrides["spacing"] = args.spacing
    model_config(args.model, recipe.config, overrides)  # validates the overrides before any work
    init_arg = args.init_from if args.init_from is not None else recipe.init_from
    init_from = None
    if init_arg not in ("auto", "none"):
        from darswin_jax.models.io import check_init_run

        init_dir = resolve_workdir(init_arg)
        check_init_run(args.model, init_dir)  # before the data is opened; the config is checked when it loads
        init_from = str(init_dir)
    elif args.pretrain_steps is not None and init_arg != "auto":
        raise ValueError(f"--pretrain-steps sets the length of --init-from auto, not of --init-from {init_arg}")
    if args.silog_lambda is not None and not 0.0 <= args.silog_lambda <= 1.0:
        raise ValueError(f"--silog-lambda must lie in [0, 1], got {args.silog_lambda}")
    run = RunConfig(
        xi_range=xi_range,
        lens_family=None if family is None else family.spec(),
        band=args.xi_band,
        model=args.model,
        config=recipe.config,
        overrides=overrides,
        data=_data_field(args.data),
        epochs=args.epochs,
        **_run_fields(args, recipe, epochs=args.epochs),
        **({} if args.silog_lambda is None else {"silog_lambda": args.silog_lambda}),
        data_options=_scene_options(args),
        init_from=init_from,
        loader_options={"render_size": args.render_size or 512, "augment": _augment(args, recipe)},
    )

    if args.workdir is None:
        workdir = default_workdir(args.model, args.xi_band, xi_range, run.lens_family)
    else:
        workdir = pathlib.Path(args.workdir)
    check_writable(cache_dir(), "DARSWIN_CACHE")  # before the pre-training, which caches there
    # Locked from here (train() takes the same lock again): a second train.py into the folder fails now, not after a
    # pre-training.
    with run_lock(workdir, enabled=jax.process_index() == 0):
        if init_arg == "auto":
            check_workdir(workdir, resume=False)  # as train() will, but before the pre-training
            pre = _auto_pretraining(run, args)
            if pre is not None:
                pre_dir, pre_summary = cached_pretraining(pre, progress=not args.no_progress)
                if pre_summary is not None and train_exit_status(pre_summary):  # stopped by a signal: so is this run
                    print(f"train.py: the pre-training stopped; run the same command again to resume it ({pre_dir})")
                    return train_exit_status(pre_summary)
                run.init_from = str(pre_dir)
        summary = train(run, workdir, progress=not args.no_progress)
    if args.workdir is None and jax.process_index() == 0:
        point_latest(workdir.resolve())
    return train_exit_status(summary)


# Flags of a depth run that a lens-estimator run does not take (what each would mean there is undefined).
_DEPTH_ONLY = (("xi_band", "--xi-band"), ("xi_range", "--xi-range"), ("spacing", "--spacing"),
               ("init_from", "--init-from"), ("pretrain_steps", "--pretrain-steps"), ("silog_lambda", "--silog-lambda"),
               ("distributed", "--distributed"))  # fmt: skip


def _train_lens(args: argparse.Namespace) -> int:
    """train.py --task lens: the lens estimator on built-in scenes (or a panorama folder) through the recipe's
    lenses (or --lens-family's); runs/latest-lens points at the finished run."""

    from darswin_jax.data import lens_distribution
    from darswin_jax.models.io import model_config
    from darswin_jax.rundir import RunConfig, default_workdir
    from darswin_jax.train.loop import train

    for attr, flag in _DEPTH_ONLY:
        if getattr(args, attr) not in (None, False):
            raise ValueError(f"{flag} is a depth-training flag; --task lens does not take it")
    if args.model not in (None, "lens-estimator"):
        raise ValueError(f"--task lens trains the lens estimator; --model {args.model} is a depth model")
    if _native_data(args.data):
        raise ValueError(
            "--task lens: a fisheye folder's images have their cameras' fixed lenses; train the estimator on built-in "
            "scenes or a panorama folder (--data PANORAMAS), which it sees through many lenses"
        )
    recipe = LENS_QUICK if args.quick else LENS
    config_name = args.config or recipe.config
    overrides = model_overrides(args.overrides, "lens-estimator", config_name)
    config = model_config("lens-estimator", config_name, overrides)
    lenses = lens_distribution(args.lens_family or recipe.lenses)
    lenses.check(config.fov_deg)  # the fold of any lens, before any work
    run = RunConfig(
        xi_range=None,
        lens_family=lenses.spec(),
        model="lens-estimator",
        config=config_name,
        overrides=overrides,
        data=_data_field(args.data),
        epochs=args.epochs,
        **_run_fields(args, recipe, epochs=args.epochs),
        data_options=_scene_options(args, recipe.scenes),
        loader_options={
            "render_size": args.render_size or recipe.render_size,
            "augment": _augment(args, recipe),
            "size": config.image_size,
            "fov_deg": config.fov_deg,
        },  # fmt: skip
    )
    workdir = pathlib.Path(args.workdir) if args.workdir else default_workdir("lens-estimator", None, None, "mix")
    summary = train(run, workdir, progress=not args.no_progress)
    _finish_lens_run(workdir, summary)
    return train_exit_status(summary)


def _finish_lens_run(workdir: pathlib.Path, summary: dict) -> None:
    """A finished lens-estimator run (fresh or resumed) under runs/ becomes runs/latest-lens, the estimator that
    predict.py / evaluate.py --lens auto take; prints how to use it."""
    import jax

    from darswin_jax.rundir import RUNS_DIR, point_latest
    from darswin_jax.train.lens_estimation import LATEST_LENS

    if summary["step"] < summary["steps"] or summary["interrupted"] or jax.process_index() != 0:
        return
    if workdir.resolve().parent == RUNS_DIR.resolve():
        point_latest(workdir.resolve(), name=LATEST_LENS)
        use = "--lens auto"
    else:
        use = f"--lens auto --lens-model {workdir}"
    print(f"estimate a photo's lens: python predict.py PHOTO {use}", flush=True)


def _native_data(folders: list[str] | None) -> bool:
    """Whether the --data folders are native fisheye folders (FileNotFoundError for a missing one; ValueError for
    several panorama folders or a mix)."""
    from darswin_jax.data.fisheye_folders import is_fisheye_folder

    if not folders:
        return False
    for folder in folders:
        if not pathlib.Path(folder).is_dir():
            raise FileNotFoundError(f"--data {folder} is not a folder")
    fisheye = [is_fisheye_folder(f) for f in folders]
    if len(folders) > 1 and not all(fisheye):
        other = next(f for f, ok in zip(folders, fisheye, strict=True) if not ok)
        raise ValueError(
            f"--data {other}: several --data folders train together only as native fisheye folders (images/, "
            "depth/, calib.* or calib/)"
        )
    return all(fisheye)


def _data_field(folders: list[str] | None):
    """RunConfig.data: None, one resolved folder, or the list of several."""
    if not folders:
        return None
    paths = [str(pathlib.Path(f).resolve()) for f in folders]
    return paths[0] if len(paths) == 1 else paths


def _scene_options(args: argparse.Namespace, style: str = DEFAULT_STYLE) -> dict[str, Any]:
    """The data options of the built-in scenes ({} for --data), of `style` unless --scenes says; the seed only when
    not 0, so that a seed-0 run's run.json and its cached pre-training keep one name."""
    if args.data is not None:
        if args.scene_seed is not None or args.panoramas is not None or args.scenes is not None:
            raise ValueError(
                "--scene-seed, --panoramas and --scenes choose the built-in scenes; they do not apply with --data"
            )
        return {}
    count = PANORAMAS if args.panoramas is None else args.panoramas
    style = style if args.scenes is None else args.scenes
    return {"count": count, "style": style, **({"seed": args.scene_seed} if args.scene_seed else {})}


def _auto_pretraining(run, args: argparse.Namespace):
    """The built-in pre-training `--init-from auto` runs first for `run`, or None (saying why not)."""
    from darswin_jax.train.pretraining import auto_pretraining_applies, builtin_pretraining

    why_not = auto_pretraining_applies(run)
    if why_not is None and args.distributed:
        why_not = "--distributed (pre-train with pretrain.py and pass --init-from RUN)"
    if why_not is not None:
        if args.pretrain_steps is not None:
            raise ValueError(f"--pretrain-steps: there is no --init-from auto pre-training here: {why_not}")
        print(f"no encoder pre-training: {why_not}", flush=True)
        return None
    return builtin_pretraining(
        model=run.model,
        xi_range=run.xi_range,
        band=run.band,
        config=run.config,
        overrides=run.overrides,
        steps=args.pretrain_steps if args.pretrain_steps is not None else PRETRAIN.steps,
        seed=run.seed,
        render_size=run.loader_options["render_size"],
        style=run.data_options.get("style", DEFAULT_STYLE),
    )


# ---------------------------------------------------------------------------------------------------------------------
def pretrain_parser() -> argparse.ArgumentParser:
    from darswin_jax.models.io import CLASSIFIERS

    d = PRETRAIN
    p = argparse.ArgumentParser(
        prog="pretrain.py",
        description="Pre-train an encoder for classification on fisheye images of one ξ band (a classifier: the "
        "encoder, mean pool, linear head; DarSwin's by default, --model for a baseline's). --data is an image-folder "
        "dataset (one subfolder per class; each photo is seen as a pinhole view of --photo-fov-deg through the "
        f"sampled lens); without it, built-in procedural scenes labelled by room size ({d.panoramas} scenes, "
        f"{d.classes} classes, none of them a scene of the depth data). The recipe is "
        "darswin_jax.train.recipes.PRETRAIN, for train.py's default model. Writes runs/<model>-<band>-<time> "
        "(runs/latest is left to depth runs); then train.py --init-from RUN starts a depth model from it.",
    )
    xi = p.add_mutually_exclusive_group()
    xi.add_argument("--xi-band", choices=BANDS, help="ξ band of the distorted images")
    xi.add_argument("--xi-range", nargs=2, type=float, metavar=("LO", "HI"), help="a custom ξ range in [0, 1]")
    p.add_argument(
        "--model", default="darswin-classifier", choices=CLASSIFIERS,
        help="the classifier of the encoder to pre-train: darswin-classifier (DarSwin-Unet's, the default), "
        "swin-classifier (swin-unet's and swin-upernet's), swin-undis-classifier (on the partial cubemap: "
        "swin-undis-unet's and swin-undis-upernet's), dat-classifier (dat-upernet's), cnn-classifier (cnn-unet's)",
    )  # fmt: skip
    p.add_argument(
        "--config", default=None, choices=CONFIG_NAMES,
        help=f"model configuration (default {d.config}, train.py's default, for DarSwin; tiny for a baseline, "
        "which has tiny and paper); it must be the config of the train.py run that will load it",
    )  # fmt: skip
    p.add_argument("--data", default=None, help="image-folder dataset: DATA/<class>/<image> (default: built-in)")
    p.add_argument(
        "--photo-fov-deg", type=positive_arg(float), default=90.0,
        help="--data: horizontal field of view of the photos, degrees (default 90)",
    )  # fmt: skip
    p.add_argument("--panoramas", type=positive_arg(), default=d.panoramas, help="built-in: scenes to generate")
    p.add_argument(
        "--scenes",
        choices=TRAIN_STYLES,
        default=DEFAULT_STYLE,
        help=f"built-in: style of the scenes (default {DEFAULT_STYLE}; docs/data.md#built-in-scenes)",
    )
    p.add_argument(
        "--classes", type=positive_arg(), default=d.classes, help=f"built-in: room-size classes ({d.classes})"
    )
    p.add_argument("--steps", type=positive_arg(), default=None, help=f"steps (default {d.steps})")
    _add_run_arguments(p, recipe=d, val_images=d.val_images)
    return p


def pretrain_main(argv: Sequence[str] | None = None) -> int:
    from darswin_jax.rundir import RunFolderBusy

    args = pretrain_parser().parse_args(argv)
    try:
        return _pretrain(args)
    except (ValueError, FileNotFoundError, FloatingPointError, RunFolderBusy) as err:
        return fail("pretrain.py", err)


def _pretrain(args: argparse.Namespace) -> int:
    import jax

    from darswin_jax.data import ImageFolderClasses, resolve_xi_range
    from darswin_jax.models.io import model_config
    from darswin_jax.rundir import RunConfig, default_workdir
    from darswin_jax.train.loop import train

    if args.resume:
        return _resume(args, "pretrain.py")
    if args.extend_to is not None:
        raise ValueError(
            "--extend-to lengthens a run being resumed: use it with --resume (or set --steps of a new run)"
        )
    if args.xi_band is None and args.xi_range is None:
        raise ValueError("choose the ξ of the distorted images with --xi-band or --xi-range LO HI")
    xi_range = resolve_xi_range(args.xi_band, args.xi_range)
    recipe = PRETRAIN
    config = args.config or (recipe.config if args.model == "darswin-classifier" else "tiny")
    if args.data is not None:
        classes = ImageFolderClasses(args.data, photo_fov_deg=args.photo_fov_deg)  # validates the folder now
        num_classes, data_options = classes.num_classes, {"photo_fov_deg": args.photo_fov_deg}
        loader_options = {"augment": _augment(args, recipe), "random_yaw": False}  # the photo is in front
    else:
        num_classes = args.classes
        data_options = {"count": args.panoramas, "num_classes": args.classes, "style": args.scenes}
        loader_options = {"augment": _augment(args, recipe)}
    loader_options["render_size"] = args.render_size or 512
    overrides = {**model_overrides(args.overrides, args.model, config), "num_classes": int(num_classes)}
    model_config(args.model, config, overrides)  # validates before any work
    run = RunConfig(
        xi_range=xi_range,
        band=args.xi_band,
        model=args.model,
        config=config,
        overrides=overrides,
        data=str(pathlib.Path(args.data).resolve()) if args.data else None,
        **_run_fields(args, recipe),
        data_options=data_options,
        loader_options=loader_options,
    )
    workdir = pathlib.Path(args.workdir) if args.workdir else default_workdir(run.model, args.xi_band, xi_range, None)
    summary = train(run, workdir, progress=not args.no_progress)
    if summary["step"] >= summary["steps"] and jax.process_index() == 0:  # runs/latest stays the last depth run
        print(f"start a depth model from it: python train.py --xi-band ... --init-from {workdir}", flush=True)
    return train_exit_status(summary)


# ---------------------------------------------------------------------------------------------------------------------
def _lens_spec(text: str):
    """--lens [LABEL=]SPEC → (label, lens), or "auto"; a bad spec is an argparse error naming the problem."""
    from darswin_jax.train.evaluate import named_lens

    if text.strip().lower() == "auto":
        return "auto"
    try:
        return named_lens(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate.py",
        description="Evaluate trained runs on the fixed-ξ test sets (ξ = 0, 0.05, ..., 1): writes "
        "<workdir>/eval/metrics.csv, metrics.json, delta1_vs_xi.png and abs_rel_vs_xi.png (training band shaded), "
        "and the median-scaled scores (columns *_med) in delta1_med_vs_xi.png and abs_rel_med_vs_xi.png. "
        "The metrics files keep the scores of ξ not evaluated this time if they came from the same checkpoint and "
        "options.",
    )
    p.add_argument(
        "--workdir",
        action="append",
        default=[],
        metavar="DIR",
        help="run folder (default runs/latest); repeat to compare several runs on one plot",
    )
    xi = p.add_mutually_exclusive_group()
    xi.add_argument("--all-xi", action="store_true", help="all 21 test sets ξ = 0 ... 1.0 (the default)")
    xi.add_argument("--xi", nargs="+", type=float, metavar="X", help="only these test ξ values")
    p.add_argument(
        "--lens",
        action="append",
        default=[],
        type=_lens_spec,
        metavar="[LABEL=]SPEC",
        help="also a test set through this lens (repeatable), scored and floored like the ξ sets, into "
        f"eval/lens_metrics.csv and lens_delta1.png: {lens_text.LENS_SPEC_HELP}; or auto: also score every set with "
        "each image's lens estimated by the lens estimator of --lens-model, beside the calibrated scores, into "
        "eval/lens_auto.csv and lens_auto.png (without another --lens: the ξ sets and the lenses of "
        "darswin_jax.train.lens_estimation.auto_test_lenses: unified ξ 1.5-3, equidistant, equisolid, three "
        "Kannala-Brandt calibrations, KITTI-360 and WoodScape)",
    )
    p.add_argument(
        "--lens-model",
        default=None,
        metavar="RUN",
        help="--lens auto: the lens-estimator run (default runs/latest-lens, the last train.py --task lens)",
    )
    p.add_argument("--label", action="append", default=None, help="legend label per --workdir")
    p.add_argument(
        "--data",
        action="append",
        default=None,
        metavar="FOLDER",
        help="panorama folder (default: the run's own data), or native fisheye folders (repeatable): their test split "
        "scored through each image's own camera, one row per camera, into eval/metrics.csv and camera_metrics.png",
    )
    p.add_argument(
        "--scenes",
        choices=SCENE_STYLES,
        default=None,
        help="score a run trained on built-in scenes on the test split of this scene style instead of its own "
        "(heldout: the style no training uses, heldout-level: its scenes through a level camera; "
        "docs/data.md#built-in-scenes), into <workdir>/eval-<style>/",
    )
    p.add_argument(
        "--level",
        action="store_true",
        help="level each test image by its scene's recorded camera pitch and roll before predicting (the camera's "
        "gravity, as an IMU gives it), scoring the pixels whose ray stays in the level view; built-in randomised "
        "scenes only; into <workdir>/eval[-<style>]-levelled/",
    )
    p.add_argument("--num-images", type=positive_arg(), default=None, help="only the first N test images")
    p.add_argument("--batch-size", type=positive_arg(), default=8)
    p.add_argument(
        "--step",
        type=int,
        default=None,
        help="checkpoint step (default: the latest; a damaged latest one falls back to the newest intact one)",
    )
    p.add_argument(
        "--out", default=None, help="folder of the plots (default: the run's eval/; runs/compare for several runs)"
    )
    p.add_argument(
        "--render-size",
        type=positive_arg(),
        default=None,
        help="test fisheyes' render size before the resize to 64 px (default 512, as published, for every run)",
    )
    p.add_argument(
        "--no-floor",
        action="store_true",
        help="skip the image-blind floors (best constant, per-pixel mean map, per-image median constant)",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


# evaluate.py's console table: the metric scores, the median-scaled ones (delta1_med, abs_rel_med), and the floors'
# δ1: the best constant and the mean map, then the scale-aware per-image median constant and median-scaled mean map.
_SCORES_HEAD = f"{'delta1':>9}{'abs_rel':>9}{'rmse':>9}{'delta1_med':>12}{'abs_rel_med':>12}"
_FLOORS_LEAD = "  | floor delta1:"
_FLOORS_HEAD = _FLOORS_LEAD + f"{'constant':>10}{'mean map':>10}{'image median':>14}{'mean map med':>14}"


def _scores(r: dict) -> str:
    nan = float("nan")  # a row kept from an evaluation before the median-scaled scores lacks them
    return (
        f"{r['delta1']:>9.4f}{r['abs_rel']:>9.4f}{r['rmse']:>9.4f}"
        f"{r.get('delta1_med', nan):>12.4f}{r.get('abs_rel_med', nan):>12.4f}"
    )


def _floors(f: dict) -> str:
    nan = float("nan")
    return (
        "  |" + " " * (len(_FLOORS_LEAD) - 3) + f"{f['constant_delta1']:>10.4f}{f['per_pixel_mean_delta1']:>10.4f}"
        f"{f.get('per_image_median_delta1', nan):>14.4f}{f.get('per_pixel_mean_delta1_med', nan):>14.4f}"
    )


def evaluate_main(argv: Sequence[str] | None = None) -> int:
    args = evaluate_parser().parse_args(argv)
    try:
        from darswin_jax.data.bands import TEST_XIS
        from darswin_jax.train.evaluate import evaluate_runs

        auto = "auto" in args.lens
        args.lens = [x for x in args.lens if x != "auto"]
        if args.lens_model is not None and not auto:
            raise ValueError("--lens-model is the lens estimator of --lens auto; add --lens auto")
        native = _native_data(args.data)
        if args.data is None and (args.xi or args.all_xi or args.lens or auto):  # a run trained on fisheye folders?
            from darswin_jax.rundir import load_run_config, resolve_workdir

            runs = [load_run_config(resolve_workdir(w)) for w in args.workdir or [None]]
            native = any(r.xi_range is None and r.lens_family is None and r.data for r in runs)
        if native and (args.xi or args.all_xi or args.lens or auto):
            raise ValueError(
                "--data: a fisheye folder is scored through each image's own camera: leave out --xi, --all-xi, --lens"
            )
        if args.data and not native and len(args.data) > 1:
            raise ValueError("--data: several folders are scored together only as native fisheye folders")
        out = evaluate_runs(
            args.workdir or [None],
            args.xi if args.xi else TEST_XIS,
            out_dir=args.out,
            labels=args.label,
            data=_data_field(args.data),
            scenes=args.scenes,
            num_images=args.num_images,
            batch_size=args.batch_size,
            step=args.step,
            progress=not args.no_progress,
            floor=not args.no_floor,
            render_size=args.render_size,
            lenses=args.lens,
            auto_lens=auto,
            lens_model=args.lens_model,
            level=args.level,
        )
    except (ValueError, FileNotFoundError) as err:
        return fail("evaluate.py", err)
    for res in out["results"]:
        print(f"{res['label']} (step {res['step']}):")
        if "cameras" in res:
            print("  camera                    delta1  abs_rel   rmse  images")
            for r in res["cameras"]:
                print(
                    f"  {r['camera'][:24]:<24}  {r['delta1']:.4f}  {r['abs_rel']:.4f}  {r['rmse']:.4f}  {r['n_images']}"
                )
            continue
        floor = {f["xi"]: f for f in res.get("floor", [])}
        print("   xi" + _SCORES_HEAD + (_FLOORS_HEAD if floor else ""))
        for r in res["rows"]:
            print(f"  {r['xi']:.2f}" + _scores(r) + (_floors(floor[r["xi"]]) if r["xi"] in floor else ""))
        if res["options"].get("level"):
            kept = [r["level_coverage"] for r in res["rows"] if "level_coverage" in r]
            print(f"  levelled by each scene's camera tilt: {100 * min(kept):.1f}-{100 * max(kept):.1f} % of the "
                  "valid pixels in the level view, scored")  # fmt: skip
        if res.get("lenses"):
            print(f"  {'lens':<24}" + _SCORES_HEAD + (_FLOORS_HEAD if "constant_delta1" in res["lenses"][0] else ""))
            for r in res["lenses"]:
                print(f"  {r['label'][:24]:<24}" + _scores(r) + (_floors(r) if "constant_delta1" in r else ""))
        if res.get("lens_auto"):
            est = res["lens_estimator"]
            print(f"  with the estimated lens ({est['workdir']}, step {est['step']}):")
            print(f"  {'set':<16}{'xi true':>8}{'xi est':>8}{'xi err':>8}{'px err':>8}{'delta1':>9}{'d1 auto':>9}")
            for r in res["lens_auto"]:
                print(f"  {r['set'][:16]:<16}{r['xi_true']:>8.3f}{r['xi_est_mean']:>8.3f}{r['xi_mae']:>8.3f}"
                      f"{r['radius_px']:>8.2f}{r['delta1']:>9.4f}{r['delta1_auto']:>9.4f}")  # fmt: skip
    for path in out["metrics_files"] + out["plots"]:
        print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------------------------------------------------
def predict_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="predict.py",
        description="Depth for your own fisheye photo. With --xi the FOV circle inscribed in the centred square is "
        "fitted to the model's 175° view; with --calib the photo is remapped exactly to its radially symmetric camera "
        "(non-radial terms removed), centred on its principal point, its calibrated lens' 175° circle fitted to the "
        "model's view, and the model samples it through that lens. Resized to 64 px; writes <out>.png (colourised) "
        "and <out>.npy (metres). With neither (--lens auto) the lens is estimated from the photo by the lens "
        "estimator (train.py --task lens) and written to <out>_lens.json.",
    )
    p.add_argument("image", help="the fisheye photo (PNG, JPEG, ...)")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--xi",
        type=float,
        default=None,
        help="the lens' unified-model ξ >= 0 (the built-in data: 0-1; real fisheyes are often 1.5-2.5)",
    )
    which.add_argument(
        "--lens",
        choices=("auto",),
        default=None,
        help="auto (also what happens without --xi and --calib): estimate the lens from the photo with the lens "
        "estimator of --lens-model (train.py --task lens), print it, write it to <out>_lens.json and use it; the "
        "photo's 175° circle is taken as inscribed in its centred square",
    )
    which.add_argument(
        "--calib",
        default=None,
        metavar="FILE",
        help="the photo's camera calibration: a KITTI-360 / camodocal MEI YAML, a WoodScape JSON, an OpenCV fisheye "
        "calibration (K, D and the image size, as cv2.FileStorage writes them in YAML, JSON or XML; with K and D only "
        "the photo's own size is taken) or a text file holding a lens spec (docs/lenses.md#real-cameras-kitti-360-"
        "woodscape-opencv)",
    )
    p.add_argument(
        "--fov-deg",
        type=_fov_arg,
        default=lens.DEFAULT_FOV_DEG,
        help="the photo's field of view with --xi or a --calib lens spec (default 175; other --calib files give "
        "their own)",
    )
    p.add_argument(
        "--circle",
        choices=("inscribed", "auto"),
        default="inscribed",
        help="without --calib, where the photo's FOV circle is: inscribed in the centred square of the shorter side "
        "(default), or auto: found in the photo against its dark surround (an off-centre or smaller circle; the "
        "inscribed one where none is seen, e.g. a full-frame fisheye)",
    )
    p.add_argument(
        "--tilt",
        type=_tilt_arg,
        default=None,
        metavar="PITCH,ROLL",
        help="the camera's pitch and roll in degrees (from its IMU or mount): pitch > 0 looks up, roll > 0 turns the "
        "camera anticlockwise about its optical axis as seen from behind it; the view is levelled before the model "
        "reads it and the depth mapped back (pixels that leave the level view get none)",
    )
    p.add_argument("--workdir", default=None, help="run folder (default runs/latest)")
    p.add_argument(
        "--lens-model",
        default=None,
        metavar="RUN",
        help="--lens auto: the lens-estimator run (default runs/latest-lens, the last train.py --task lens)",
    )
    p.add_argument(
        "--step",
        type=int,
        default=None,
        help="checkpoint step (default: the latest; a damaged latest one falls back to the newest intact one)",
    )
    p.add_argument("--out", default=None, help="output path prefix (default <image stem>_depth)")
    p.add_argument(
        "--onnx",
        default=None,
        metavar="FILE",
        help="run this exported ONNX model (python -m darswin_jax.export) with onnxruntime instead of a run folder; "
        "its lens, size and normalisation come from FILE.json (a baked-lens model needs no --xi)",
    )
    return p


def _fov_arg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a field of view in degrees, got {text!r}") from None
    if not (0.0 < v < 360.0):  # NaN fails too
        raise argparse.ArgumentTypeError(f"a field of view lies between 0 and 360 degrees, got {text}")
    return v


def predict_main(argv: Sequence[str] | None = None) -> int:
    args = predict_parser().parse_args(argv)
    if args.onnx is not None and any(v is not None for v in (args.calib, args.workdir, args.step, args.lens,
                                                              args.lens_model, args.tilt)):  # fmt: skip
        err = ValueError(
            "--onnx runs an exported model: --calib, --lens, --lens-model, --tilt, --workdir and --step do not apply"
        )
        return fail("predict.py", err)
    try:
        if args.onnx is not None:
            from darswin_jax.train.predict import predict_onnx

            out = predict_onnx(args.image, args.onnx, args.xi, fov_deg=args.fov_deg, out=args.out, circle=args.circle)
        else:
            out = _predict(args)
    except (ValueError, FileNotFoundError, ImportError) as err:
        return fail("predict.py", err)
    d = out["depth"][out["mask"]]
    print(
        f"depth {d.min():.2f}-{d.max():.2f} m (median {float(sorted(d)[len(d) // 2]):.2f} m) over "
        f"{out['mask'].sum()} pixels; wrote {out['png']} and {out['npy']}"
    )
    return 0


def _tilt_arg(text: str) -> tuple[float, float]:
    """--tilt PITCH,ROLL → (pitch, roll) degrees; an argparse error naming the problem otherwise."""
    from darswin_jax.level import tilt_rotation

    try:
        pitch, roll = (float(x) for x in text.split(","))
        tilt_rotation(pitch, roll)  # the angles' bounds
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected PITCH,ROLL in degrees within ±90 (e.g. 10,-3), got {text!r}"
        ) from None
    return pitch, roll


def _predict(args: argparse.Namespace) -> dict[str, Any]:
    from darswin_jax.train.predict import predict_photo

    return predict_photo(
        args.image,
        args.xi,
        calib=args.calib,
        fov_deg=args.fov_deg,
        workdir=args.workdir,
        out=args.out,
        step=args.step,
        lens_model=args.lens_model,
        circle=args.circle,
        tilt=args.tilt,
    )
