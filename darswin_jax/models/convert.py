"""Weight converter: a PyTorch state dict of the published DarSwin-Unet → our DarSwinUnet parameters.

    python -m darswin_jax.models.convert WEIGHTS.{pth,npz} --out runs/published-gp4   # writes an orbax workdir
    python -m darswin_jax.models.convert --check tests/golden/model_small.npz          # parity check, exit 1 > tol

Input: an ``.npz`` of arrays under their PyTorch names (optionally prefixed ``param/``), or the authors' ``.pth``
checkpoint (read with ``torch.load(..., weights_only=True)`` when torch is installed; the state dict may sit under
``model_state_dict``/``state_dict``/``model``). Names may carry the ``swin_unet.`` and ``module.`` prefixes.

Layouts: PyTorch Linear (out, in) → kernel (in, out); Conv2d (out, in, kh, kw) → (kh, kw, in, out); ConvTranspose2d
(in, out, kh, kw) → (kh, kw, in, out). Blocks of a stage are stacked on a leading axis. The relative-bias tables
keep the published row order (signed offset, negatives wrapping). The shifted-window ``attn_mask`` buffers are
checked against our own masks and dropped. The configuration is read from the shapes; the head BatchNorm eps is
set to the published value (= embed_dim).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from darswin_jax.models.config import ModelConfig, get_config, stage_geometry
from darswin_jax.models.darswin_unet import DarSwinUnet
from darswin_jax.models.io import save_model
from darswin_jax.models.swin import shift_window_mask

__all__ = [
    "ConversionError",
    "config_from_state_dict",
    "convert_state_dict",
    "load_published",
    "load_state_dict",
    "main",
]

_PREFIXES = ("module.", "swin_unet.")
_BLOCK_KEYS = {  # torch name inside a block → (our stacked name, layout)
    "norm1.weight": ("norm1_scale", "id"),
    "norm1.bias": ("norm1_bias", "id"),
    "attn.qkv.weight": ("qkv_kernel", "linear"),
    "attn.qkv.bias": ("qkv_bias", "id"),
    "attn.proj.weight": ("proj_kernel", "linear"),
    "attn.proj.bias": ("proj_bias", "id"),
    "attn.a_p": ("a_p", "id"),
    "attn.b_p": ("b_p", "id"),
    "attn.a_r": ("a_r", "id"),
    "attn.b_r": ("b_r", "id"),
    "norm2.weight": ("norm2_scale", "id"),
    "norm2.bias": ("norm2_bias", "id"),
    "mlp.fc1.weight": ("fc1_kernel", "linear"),
    "mlp.fc1.bias": ("fc1_bias", "id"),
    "mlp.fc2.weight": ("fc2_kernel", "linear"),
    "mlp.fc2.bias": ("fc2_bias", "id"),
}


class ConversionError(ValueError):
    """The state dict does not fit the model: lists every missing, unexpected and mis-shaped key."""


def _to_ours(array: np.ndarray, layout: str) -> np.ndarray:
    if layout == "id":
        return array
    if layout == "linear":  # (out, in) → (in, out)
        return array.T
    if layout == "conv":  # (out, in, kh, kw) → (kh, kw, in, out)
        return array.transpose(2, 3, 1, 0)
    if layout == "conv_transpose":  # (in, out, kh, kw) → (kh, kw, in, out)
        return array.transpose(2, 3, 0, 1)
    if layout == "conv1x1":  # (out, in, 1, 1) → (in, out)
        return array[:, :, 0, 0].T
    raise AssertionError(layout)


def _torch_shape(shape: tuple[int, ...], layout: str) -> tuple[int, ...]:
    if layout == "linear":
        return shape[::-1]
    if layout == "conv":
        kh, kw, cin, cout = shape
        return (cout, cin, kh, kw)
    if layout == "conv_transpose":
        kh, kw, cin, cout = shape
        return (cin, cout, kh, kw)
    if layout == "conv1x1":
        cin, cout = shape
        return (cout, cin, 1, 1)
    return shape


def strip_prefixes(state_dict: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop the ``param/``, ``module.`` and ``swin_unet.`` prefixes of the published names."""
    out = {}
    for name, value in state_dict.items():
        if name.startswith("param/"):
            name = name[len("param/") :]
        for prefix in _PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix) :]
        out[name] = np.asarray(value)
    return out


def load_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read a published state dict (prefixes stripped) from ``.npz`` (arrays by PyTorch name; in a golden-format
    file only the ``param/*`` entries) or ``.pth`` (``torch.load(weights_only=True)``, torch optional)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            names = list(z.files)
            if any(n.startswith("param/") for n in names):  # golden format: params plus inputs and outputs
                names = [n for n in names if n.startswith("param/")]
            return strip_prefixes({n: z[n] for n in names})
    if path.suffix in (".pth", ".pt", ".ckpt"):
        try:
            import torch
        except ImportError as err:
            raise ImportError(
                f"reading {path} needs PyTorch (pip install torch); or export the state dict to .npz"
            ) from err
        obj = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("model_state_dict", "state_dict", "model"):
            if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
                obj = obj[key]
                break
        if not isinstance(obj, Mapping):
            raise ValueError(f"{path} does not hold a state dict (got {type(obj).__name__})")
        return strip_prefixes({k: v.detach().cpu().numpy() for k, v in obj.items() if hasattr(v, "detach")})
    raise ValueError(f"unsupported weights file {path}: expected .npz or .pth")


def config_from_state_dict(sd: Mapping[str, np.ndarray], base: str = "paper", **overrides) -> ModelConfig:
    """Read embed_dim, depths and heads from the shapes; the head BatchNorm gets the published eps (= embed_dim)."""
    if "patch_embed.proj1.weight" not in sd:
        raise ConversionError("missing key patch_embed.proj1.weight: not a DarSwin-Unet state dict")
    embed_dim = int(sd["patch_embed.proj1.weight"].shape[0])
    depths, heads = [], []
    i = 0
    while f"layers.{i}.blocks.0.attn.a_p" in sd:
        n = 0
        while f"layers.{i}.blocks.{n}.norm1.weight" in sd:
            n += 1
        depths.append(n)
        heads.append(int(sd[f"layers.{i}.blocks.0.attn.a_p"].shape[1]))
        i += 1
    if not depths:
        raise ConversionError("no encoder blocks (layers.0.blocks.0.*) in the state dict")
    fields = dict(
        embed_dim=embed_dim,
        depths=tuple(depths),
        num_heads=tuple(heads),
        qkv_bias="layers.0.blocks.0.attn.qkv.bias" in sd,
        head_bn_eps=float(embed_dim),  # BatchNorm2d(C, C) in the published head
        head_bn_init_scale=1.25 * embed_dim**0.5,
    )
    fields.update(overrides)
    return get_config(base, **fields)


def _expected(config: ModelConfig) -> dict[str, tuple[tuple, str, tuple[int, ...]]]:
    """torch name → (our state path, layout, our shape[, block index]) for every expected parameter and buffer."""
    n = config.num_stages
    model = nnx.eval_shape(lambda: DarSwinUnet(config, rngs=nnx.Rngs(params=0, dropout=1)))
    state = nnx.to_pure_dict(nnx.state(model))

    def shape_of(path):
        node = state
        for p in path:
            node = node[p]
        return tuple(node.shape)

    table: dict[str, tuple] = {}

    def add(name, path, layout, block=None):
        shape = shape_of(path)
        if block is not None:
            shape = shape[1:]
        table[name] = (path, layout, shape, block)

    pe = ("encoder", "patch_embed")
    add("patch_embed.proj1.weight", (*pe, "proj1_kernel"), "conv")
    add("patch_embed.proj1.bias", (*pe, "proj1_bias"), "id")
    add("patch_embed.proj2.weight", (*pe, "proj2_kernel"), "conv")
    add("patch_embed.proj2.bias", (*pe, "proj2_bias"), "id")
    add("patch_embed.norm.weight", (*pe, "norm", "scale"), "id")
    add("patch_embed.norm.bias", (*pe, "norm", "bias"), "id")

    def blocks(torch_prefix, our_path, depth):
        for b in range(depth):
            for key, (ours, layout) in _BLOCK_KEYS.items():
                if ours == "qkv_bias" and not config.qkv_bias:
                    continue
                add(f"{torch_prefix}.blocks.{b}.{key}", (*our_path, ours), layout, block=b)

    for i in range(n):
        blocks(f"layers.{i}", ("encoder", "stages", i), config.depths[i])
        if i < n - 1:
            mp = ("encoder", "merges", i)
            add(f"layers.{i}.downsample.reduction.weight", (*mp, "reduction"), "linear")
            add(f"layers.{i}.downsample.norm.weight", (*mp, "norm_scale"), "id")
            add(f"layers.{i}.downsample.norm.bias", (*mp, "norm_bias"), "id")
    add("norm.weight", ("norm", "scale"), "id")
    add("norm.bias", ("norm", "bias"), "id")
    for j in range(n):
        if j == 0:
            prefix = "layers_up.0"
        else:
            s = n - 1 - j
            blocks(f"layers_up.{j}", ("decoder_stages", j - 1), config.depths[s])
            add(f"concat_back_dim.{j}.weight", ("concat_linears", j - 1, "kernel"), "linear")
            add(f"concat_back_dim.{j}.bias", ("concat_linears", j - 1, "bias"), "id")
            prefix = f"layers_up.{j}.upsample"
        if j < n - 1:
            add(f"{prefix}.expand.weight", ("expands", j, "expand"), "linear")
            add(f"{prefix}.norm.weight", ("expands", j, "norm_scale"), "id")
            add(f"{prefix}.norm.bias", ("expands", j, "norm_bias"), "id")
    add("norm_up.weight", ("norm_up", "scale"), "id")
    add("norm_up.bias", ("norm_up", "bias"), "id")
    for conv in ("n", "m"):
        add(f"up.{conv}.weight", ("expansion", f"{conv}_kernel"), "conv_transpose")
        add(f"up.{conv}.bias", ("expansion", f"{conv}_bias"), "id")
    add("up.norm.weight", ("expansion", "norm", "scale"), "id")
    add("up.norm.bias", ("expansion", "norm", "bias"), "id")
    for i in range(4):
        add(f"output.conv.{i}.weight", ("head", f"conv{i}_kernel"), "conv")
        add(f"output.conv.{i}.bias", ("head", f"conv{i}_bias"), "id")
    for i in range(2):
        for torch_key, ours in (
            ("weight", "scale"),
            ("bias", "bias"),
            ("running_mean", "mean"),
            ("running_var", "var"),
        ):
            add(f"output.bn.{i}.{torch_key}", ("head", f"bn{i}", ours), "id")
    add("final.weight", ("head", "final"), "conv1x1")
    return table


def _mask_names(config: ModelConfig) -> dict[str, np.ndarray]:
    """The published attn_mask buffers we recompute: torch name → expected (nW, T, T) mask."""
    n = config.num_stages
    out = {}
    for i in range(n):
        mask = shift_window_mask(stage_geometry(config, i))
        for b in range(1, config.depths[i], 2):
            out[f"layers.{i}.blocks.{b}.attn_mask"] = mask
    for j in range(1, n):
        s = n - 1 - j
        mask = shift_window_mask(stage_geometry(config, s))
        for b in range(1, config.depths[s], 2):
            out[f"layers_up.{j}.blocks.{b}.attn_mask"] = mask
    return out


def convert_state_dict(sd: Mapping[str, np.ndarray], config: ModelConfig) -> dict:
    """Published state dict (prefixes stripped) → our pure state dict (nested, as `nnx.to_pure_dict(nnx.state(m))`
    restricted to parameters and BatchNorm statistics). ConversionError lists every problem at once."""
    sd = strip_prefixes(sd)
    table = _expected(config)
    masks = _mask_names(config)
    ignored = {k for k in sd if k.endswith("num_batches_tracked")}
    missing = sorted(k for k in table if k not in sd)
    unexpected = sorted(k for k in sd if k not in table and k not in masks and k not in ignored)
    problems = []
    for name, (_, layout, shape, _) in table.items():
        if name in sd and tuple(sd[name].shape) != _torch_shape(shape, layout):
            problems.append(f"{name}: shape {tuple(sd[name].shape)}, expected {_torch_shape(shape, layout)}")
    for name, mask in masks.items():
        if name in sd and (sd[name].shape != mask.shape or not np.array_equal(sd[name], mask)):
            problems.append(f"{name}: shifted-window mask differs from the one this configuration computes")
    if missing or unexpected or problems:
        lines = [f"state dict does not fit the model (embed_dim={config.embed_dim}, depths={config.depths}):"]
        lines += [f"  missing: {k}" for k in missing]
        lines += [f"  unexpected: {k}" for k in unexpected]
        lines += [f"  mismatch: {p}" for p in problems]
        raise ConversionError("\n".join(lines))

    out: dict = {}
    stacked: dict[tuple, dict[int, np.ndarray]] = {}
    for name, (path, layout, _, block) in table.items():
        value = _to_ours(np.asarray(sd[name], np.float32), layout)
        if block is None:
            _set(out, path, value)
        else:
            stacked.setdefault(path, {})[block] = value
    for path, parts in stacked.items():
        _set(out, path, np.stack([parts[b] for b in range(len(parts))]))
    return out


def _set(tree: dict, path: tuple, value) -> None:
    for p in path[:-1]:
        tree = tree.setdefault(p, {})
    tree[path[-1]] = value


def load_published(sd: Mapping[str, np.ndarray], config: ModelConfig | None = None, *, seed: int = 0) -> DarSwinUnet:
    """A DarSwinUnet in eval mode holding the converted published weights (config read from the shapes if None)."""
    sd = strip_prefixes(sd)
    if config is None:
        config = config_from_state_dict(sd)
    ours = convert_state_dict(sd, config)
    model = DarSwinUnet(config, rngs=nnx.Rngs(params=seed, dropout=seed + 1))
    state = nnx.state(model)
    pure = nnx.to_pure_dict(state)

    def merge(dst, src):
        for k, v in src.items():
            if isinstance(v, dict):
                merge(dst[k], v)
            else:
                dst[k] = jnp.asarray(v)

    merge(pure, ours)
    nnx.replace_by_pure_dict(state, pure)
    nnx.update(model, state)
    model.eval()
    return model


# ---------------------------------------------------------------------------------------------------------------
# Golden-format parity check.

GOLDEN_INTERMEDIATES = (
    "after_patch_embed",
    "encoder_stage0_block0",
    "encoder_stage0",
    "encoder_stage1",
    "encoder_stage2",
    "encoder_stage3",
    "bottleneck",
    "decoder_stage0",
    "decoder_concat_linear1",
    "decoder_stage1",
    "decoder_concat_linear2",
    "decoder_stage2",
    "decoder_stage3",
)


def golden_inputs(z: Mapping[str, np.ndarray]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(image NHWC, xi, knn table) from a golden-format file (x NCHW, dist [ξ, f, fov], cl)."""
    image = jnp.asarray(np.asarray(z["x"], np.float32).transpose(0, 2, 3, 1))
    xi = jnp.asarray(np.asarray(z["dist"])[:, 0], jnp.float32)
    table = jnp.asarray(np.asarray(z["cl"]), jnp.int32)
    return image, xi, table


def check_file(path: str | pathlib.Path, *, tol: float = 1e-4, verbose: bool = True) -> dict[str, float]:
    """Convert a golden-format file's params, run its inputs, compare the output and the stored intermediates.

    → {name: max abs difference}; "out" is the depth output.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"check file {path} does not exist")
    with np.load(path, allow_pickle=False) as zf:
        z = {k: zf[k] for k in zf.files}
    if "x" not in z or "out" not in z:
        raise ValueError(f"{path} is not in the golden model format (needs param/*, x, dist, cl, out)")
    model = load_published(load_state_dict(path))
    image, xi, table = golden_inputs(z)
    out, inter = golden_forward(model, image, xi, table)
    ours = {"out": out, **inter}
    diffs = {}
    for key in ("out", *GOLDEN_INTERMEDIATES, "after_knn", "logits"):
        if key in z:
            ref = z[key][:, 0] if key in ("out", "logits") else z[key]
            value = np.asarray(ours[key])
            if key == "after_knn":  # ours (B, S, S, C), reference NCHW
                value = value.transpose(0, 3, 1, 2)
            diffs[key] = float(np.max(np.abs(value - ref)))
    if "final_expand_idx" in z:
        sel = model.expansion.full_samples(inter["decoder_output"])[:, z["final_expand_idx"]]
        diffs["after_final_expand_sel"] = float(
            np.max(np.abs(np.asarray(sel).transpose(0, 2, 1) - z["after_final_expand_sel"]))
        )
    if verbose:
        for k, v in diffs.items():
            print(f"{k:26s} max|diff| = {v:.3e}{'' if v <= tol else '  > tol'}")
    return diffs


@nnx.jit
def golden_forward(model: DarSwinUnet, image, xi, table):
    """Depth and every intermediate the golden file stores (plus "decoder_output", after norm_up)."""
    inter: dict = {}
    out = model(image, xi, table, intermediates=inter)
    inter["encoder_stage0_block0"] = model.encoder.stages[0].block(inter["after_patch_embed"], 0)
    return out, inter


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m darswin_jax.models.convert", description=__doc__.split("\n")[0])
    parser.add_argument("weights", nargs="?", help="published state dict (.pth or .npz) to convert")
    parser.add_argument("--out", help="workdir to write (run.json + checkpoints/0), loadable by evaluate/predict")
    parser.add_argument("--check", metavar="FILE.npz", help="golden-format file: convert, run, compare, exit 1 > tol")
    parser.add_argument("--tol", type=float, default=1e-4)
    parser.add_argument("--base", default="paper", help="named config the sizes are read onto (default paper)")
    args = parser.parse_args(argv)
    if args.check is None and args.weights is None:
        parser.error("give WEIGHTS to convert, or --check FILE.npz")
    status = 0
    if args.check is not None:
        diffs = check_file(args.check, tol=args.tol)
        worst = max(diffs.values())
        print(f"max abs difference {worst:.3e} (tolerance {args.tol:g}): {'OK' if worst <= args.tol else 'FAIL'}")
        status = 0 if worst <= args.tol else 1
    if args.weights is not None:
        sd = load_state_dict(args.weights)
        config = config_from_state_dict(sd, args.base)
        model = load_published(sd, config)
        if args.out is None:
            print(f"converted {args.weights}: {config} (give --out DIR to save it)")
        else:
            path = save_model(model, args.out, base=args.base, meta={"converted_from": str(args.weights)})
            print(f"wrote {path} (run.json, checkpoints/0)")
    return status


if __name__ == "__main__":
    sys.exit(main())
