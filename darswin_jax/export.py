"""Export a finished depth run for deployment: an ONNX graph (through jax2onnx) or a serialized StableHLO module
(through `jax.export`), from the normalised image (and, with a lens input, the lens) to metric depth.

    python -m darswin_jax.export RUN --format onnx --out model.onnx --lens unified:0.6
    python -m darswin_jax.export RUN --format stablehlo --out model.shlo --lens-input unified

The lens is either baked in (`--lens SPEC`: its sample grid and unprojection table become constants) or an input
(`--lens-input FAMILY`: the family's parameters, each (B,) float32, one per image). Beside the artefact, <out>.json
says what the graph expects (`describe`). The batch axis is symbolic in both formats.

ONNX goes through jax2onnx, but not through its own tracing of the model: jax2onnx patches `jax.numpy` while it
traces, and its patches fail under `vmap` on this JAX. The model is traced here with plain `jax.make_jaxpr`, and
jax2onnx converts a flat re-evaluation of that jaxpr (`_flat`): calls inlined, `scan`s unrolled, the total-order
comparisons (`lt_to`, ...) as plain ones (equal on every non-NaN input), and everything that does not depend on the
inputs (a baked lens' grid and tables) evaluated once, so that it lands in the graph as a constant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from darswin_jax import lens as lens_mod
from darswin_jax import lens_text
from darswin_jax.data.common import RGB_MEAN, RGB_STD
from darswin_jax.models.io import MODELS, knn_tables, load_run, model_config, require_depth_run
from darswin_jax.rundir import load_run_config, resolve_workdir, train_state

__all__ = ["FORMATS", "ONNX_OPSET", "ExportedGraph", "describe", "export_run", "graph_function", "main"]

FORMATS = ("onnx", "stablehlo")
# The ONNX opset of the exported graphs: onnxruntime 1.2x runs it, and jax2onnx 0.13 emits it.
ONNX_OPSET = 21
METADATA_VERSION = 1
# The lens families with parameters (`lens_text`), each of which --lens-input takes.
LENS_INPUT_FAMILIES = ("unified", "kb", "unified-poly", "theta-poly")


@dataclasses.dataclass
class ExportedGraph:
    """A run's prediction as a pure function of its inputs (names, shapes with "B" for the batch, dtypes)."""

    fn: Any
    input_names: list[str]
    input_shapes: list[tuple]
    input_dtypes: list[Any]
    metadata: dict[str, Any]


def _fixed_lens(curve: lens_mod.RadialLens) -> lens_mod.RadialLens:
    """`curve` as a lens without parameters: the model then treats it as every image's lens and computes its grid
    and tables once (constants of the graph), not once per image of a traced batch."""

    @lens_mod.register_lens
    @dataclasses.dataclass(frozen=True)
    class BakedLens(lens_mod.RadialLens):
        def radius(self, theta):
            return curve.radius(theta)

        def angle(self, radius):
            return curve.angle(radius)

        def radius_np(self, theta, focal=1.0):
            return curve.radius_np(theta, focal)

        def angle_np(self, radius, focal=1.0):
            return curve.angle_np(radius, focal)

        def max_angle(self) -> float:
            return curve.max_angle()

    return BakedLens()


def _exportable(model: nnx.Module, config: Any) -> Any:
    """Set `model`'s config (in place, on every module holding it) to the published final expansion: the fused one
    sizes its tiles from the batch, which a symbolic batch cannot do; both compute the same depth."""
    if getattr(config, "fused_expansion", False) is False:
        return config
    new = dataclasses.replace(config, fused_expansion=False)
    for _, module in nnx.iter_modules(model):
        if getattr(module, "config", None) is config:
            module.config = new
    return new


def _lens_family(name: str) -> type[lens_mod.RadialLens]:
    try:
        cls = lens_text.lens_class(name)
    except KeyError:
        families = ", ".join(LENS_INPUT_FAMILIES)
        raise ValueError(
            f"--lens-input {name!r}: not a lens family with parameters; choose one of {families}"
        ) from None
    if name not in LENS_INPUT_FAMILIES:
        raise ValueError(f"--lens-input {name!r}: that lens has no parameters; bake it in with --lens {name}")
    return cls


def graph_function(model: nnx.Module, model_name: str, config: Any, *, lens: str | None = None,
                   lens_input: str | None = None) -> ExportedGraph:  # fmt: skip
    """The eval-mode prediction of `model` as a pure function for export: fn(image[, lens fields...]) → (B, S, S)
    depth in metres, image (B, S, S, 3) normalised. Exactly one of `lens` (a lens spec, baked in) or `lens_input`
    (a lens family, its parameters inputs) is given."""
    if (lens is None) == (lens_input is None):
        raise ValueError("give the lens: either --lens SPEC (baked in) or --lens-input FAMILY (an input)")
    model.eval()
    config = _exportable(model, config)
    graphdef, state = nnx.split(model)
    size = config.image_size
    fov = float(getattr(config, "fov_deg", lens_mod.DEFAULT_FOV_DEG))
    names, shapes, dtypes = ["image"], [("B", size, size, 3)], [np.float32]
    meta_lens: dict[str, Any]
    if lens is not None:
        curve = lens_text.lens_from_spec(lens)
        curve.check(fov)
        baked = _fixed_lens(curve)
        table = knn_tables(model_name, config, baked)  # (1, S², k) or None

        def fn(image):
            m = nnx.merge(graphdef, state)
            if table is None:
                return m(image, baked)
            return m(image, baked, jnp.broadcast_to(table, (image.shape[0], *table.shape[1:])))

        meta_lens = {"mode": "baked", "spec": lens_text.lens_spec(curve)}
    else:
        cls = _lens_family(lens_input)
        fields = [f.name for f in dataclasses.fields(cls)]
        names += fields
        shapes += [("B",)] * len(fields)
        dtypes += [np.float32] * len(fields)
        # The unprojection table is an input: the k-NN search has a data-dependent loop, and onnxruntime's float
        # rounding moves ~1% of polar cells by one at their borders (measured), so the host computes it exactly.
        table_input = MODELS[model_name].needs_table
        if table_input:
            names.append("table")
            shapes.append(("B", size * size, 4))
            dtypes.append(np.int32)

        def fn(image, *args):
            m = nnx.merge(graphdef, state)
            curve = cls(*args[: len(fields)])
            if not MODELS[model_name].needs_table:
                return m(image, curve)
            return m(image, curve, args[len(fields)])

        meta_lens = {
            "mode": "input",
            "family": lens_input,
            "inputs": fields,
            "table": (
                {
                    "input": "table",
                    "how": f"darswin_jax.models.io.knn_tables({model_name!r}, config, lens), config "
                    f"{getattr(config, 'unproject', None)!r}: darswin_jax.export.lens_table(metadata, lens)",
                }
                if table_input
                else None
            ),
        }
    grid = config.grid_options() if hasattr(config, "grid_options") else None
    metadata = {
        "version": METADATA_VERSION,
        "model": model_name,
        "inputs": [
            {"name": n, "shape": list(s), "dtype": np.dtype(d).name}
            for n, s, d in zip(names, shapes, dtypes, strict=True)
        ],
        "image": {
            "size": size,
            "layout": "NHWC",
            "channels": "RGB",
            "normalisation": {"mean": RGB_MEAN.tolist(), "std": RGB_STD.tolist(), "on": "RGB in [0, 1]"},
            "fov_deg": fov,
        },
        "lens": meta_lens,
        "grid_options": grid,
        "output": {
            "name": "depth",
            "shape": ["B", size, size],
            "units": "metres",
            "mask": "pixels whose centre lies outside the fisheye circle (r > 1, corner pixel centres at ±1) carry no "
            "prediction: set them to 0 as predict.py does",
        },
    }
    # Through JSON: the metadata as `describe` reads it back (tuples as lists).
    return ExportedGraph(fn, names, shapes, dtypes, json.loads(json.dumps(metadata)))


def _specs(graph: ExportedGraph) -> list[jax.ShapeDtypeStruct]:
    (batch,) = jax.export.symbolic_shape("B")
    return [
        jax.ShapeDtypeStruct(tuple(batch if d == "B" else d for d in s), d_type)
        for s, d_type in zip(graph.input_shapes, graph.input_dtypes, strict=True)
    ]


# ----------------------------------------------------------------------------------------------------------------
# The flat re-evaluation of a jaxpr that jax2onnx converts.

_TOTAL_ORDER = {"lt_to": lax.lt, "le_to": lax.le, "eq_to": lax.eq}
_INLINED = {"jit": "jaxpr", "pjit": "jaxpr", "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
            "remat2": "jaxpr", "checkpoint": "jaxpr", "closed_call": "call_jaxpr"}  # fmt: skip


def _eval_flat(jaxpr, consts, *args):
    """Evaluate `jaxpr` primitive by primitive: nested calls inlined, `scan` unrolled."""
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, jax.extend.core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts, strict=True):
        env[v] = x
    for v, x in zip(jaxpr.invars, args, strict=True):
        env[v] = x
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _INLINED:
            sub = eqn.params.get(_INLINED[name]) or eqn.params.get("fun_jaxpr")
            outs = _eval_closed(sub, ins)
        elif name == "scan":
            outs = _unrolled_scan(eqn.params, ins)
        elif name in _TOTAL_ORDER:
            outs = [_TOTAL_ORDER[name](*ins)]
        elif name == "stack":  # JAX's own stack primitive (jax2onnx 0.13 knows only its own)
            axis = int(eqn.params["axis"])
            outs = [lax.concatenate([lax.expand_dims(x, (axis,)) for x in ins], axis)]
        elif name == "conv_general_dilated" and any(d != 1 for d in eqn.params["lhs_dilation"]):
            outs = [_undilated_conv(*ins, **eqn.params)]
        elif name == "reduce_window_max" and _tiles(ins[0].shape, eqn.params):
            outs = [_tile_max(ins[0], eqn.params["window_dimensions"])]
        elif name == "gather" and eqn.params["dimension_numbers"].operand_batching_dims:
            outs = [_unbatched_gather(*ins, **eqn.params)]
        else:
            out = eqn.primitive.bind(*ins, **eqn.params)
            outs = out if eqn.primitive.multiple_results else [out]
        for v, x in zip(eqn.outvars, outs, strict=True):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _unbatched_gather(operand, indices, *, dimension_numbers, **params):
    """A gather with batching dimensions (what `vmap` makes) as one without: each batch coordinate becomes an
    explicit index column (an iota), as XLA itself lowers it; jax2onnx mis-converts some batched gathers."""
    dn = dimension_numbers
    # A running count of ones, not broadcasted_iota: an iota of a symbolic shape goes through jnp.stack, which
    # jax2onnx has patched into a primitive it cannot convert on this JAX.
    # In int32: onnxruntime's CumSum has no unsigned kernels.
    ones = lax.full_like(lax.slice_in_dim(indices, 0, 1, axis=indices.ndim - 1), 1, dtype=jnp.int32)
    columns = [
        lax.convert_element_type(lax.cumsum(ones, axis=int(d)) - 1, indices.dtype)
        for d in dn.start_indices_batching_dims
    ]
    flat = lax.GatherDimensionNumbers(
        offset_dims=tuple(int(d) for d in dn.offset_dims),
        collapsed_slice_dims=tuple(sorted(int(d) for d in (*dn.collapsed_slice_dims, *dn.operand_batching_dims))),
        start_index_map=tuple(int(d) for d in (*dn.start_index_map, *dn.operand_batching_dims)),
    )
    return lax.gather_p.bind(operand, lax.concatenate([indices, *columns], indices.ndim - 1), dimension_numbers=flat,
                             **params)  # fmt: skip


def _undilated_conv(lhs, rhs, *, lhs_dilation, dimension_numbers, **params):
    """A convolution with input dilation (a transposed convolution) as one without, on the input dilated
    explicitly (zeros interleaved by reshapes): jax2onnx 0.13 gets the output size of input-dilated convolutions
    wrong (onnxruntime refuses the graph)."""
    spatial = dimension_numbers.lhs_spec[2:]
    for dim, d in zip(spatial, lhs_dilation, strict=True):
        if d == 1:
            continue
        n = lhs.shape[dim]
        x = lax.expand_dims(lhs, (dim + 1,))
        zeros = lax.full_like(x, 0)
        x = lax.concatenate([x] + [zeros] * (d - 1), dim + 1)  # (..., n, d, ...)
        x = lax.reshape(x, (*lhs.shape[:dim], n * d, *lhs.shape[dim + 1 :]))
        lhs = lax.slice_in_dim(x, 0, (n - 1) * d + 1, axis=dim)
    ones = (1,) * len(spatial)
    return lax.conv_general_dilated_p.bind(lhs, rhs, lhs_dilation=ones, dimension_numbers=dimension_numbers,
                                           **params)  # fmt: skip


def _tiles(shape, params) -> bool:
    """Whether a reduce_window is over disjoint tiles (window = stride, no padding or dilation, sizes divisible)."""
    win, strides = params["window_dimensions"], params["window_strides"]
    return (
        tuple(win) == tuple(strides)
        and all(p == (0, 0) for p in map(tuple, params["padding"]))
        and all(d == 1 for d in (*params["base_dilation"], *params["window_dilation"]))
        and all(isinstance(n, int) and n % w == 0 for n, w in zip(shape, win, strict=True) if w != 1)
    )


def _tile_max(x, window):
    """Max pooling over disjoint tiles as a reshape and a max: jax2onnx 0.13 exports an NHWC max pool as an ONNX
    MaxPool over the wrong axes (onnxruntime: "Unsupported pooling size")."""
    split, axes = [], []
    for n, w in zip(x.shape, window, strict=True):
        if w == 1:
            split.append(n)
        else:
            split += [n // w, w]
            axes.append(len(split) - 1)
    return lax.reduce_max(lax.reshape(x, tuple(split)), tuple(axes))


def _eval_closed(sub, ins):
    if hasattr(sub, "jaxpr"):  # a ClosedJaxpr
        return _eval_flat(sub.jaxpr, sub.consts, *ins)
    return _eval_flat(sub, [], *ins)


def _unrolled_scan(params, ins):
    n_consts, n_carry = params["num_consts"], params["num_carry"]
    consts, carry, xs = ins[:n_consts], ins[n_consts : n_consts + n_carry], ins[n_consts + n_carry :]
    ys_steps = []
    order = range(params["length"] - 1, -1, -1) if params["reverse"] else range(params["length"])
    for i in order:
        outs = _eval_closed(params["jaxpr"], [*consts, *carry, *(x[i] for x in xs)])
        carry, ys = outs[:n_carry], outs[n_carry:]
        ys_steps.append(ys)
    if params["reverse"]:
        ys_steps.reverse()
    n_ys = len(params["jaxpr"].out_avals) - n_carry
    # lax, not jnp: jax2onnx replaces jnp functions with its own primitives while it traces this.
    stacked = [lax.concatenate([lax.expand_dims(step[j], (0,)) for step in ys_steps], 0) for j in range(n_ys)]
    return [*carry, *stacked]


def to_onnx(graph: ExportedGraph, out: pathlib.Path) -> None:
    """Write `graph` as an ONNX model (opset `ONNX_OPSET`, dynamic batch "B")."""
    try:
        import jax2onnx
    except ImportError:
        raise ImportError('ONNX export needs the export extra: python -m pip install -e ".[export]"') from None
    specs = _specs(graph)
    closed = jax.make_jaxpr(graph.fn)(*specs)

    def flat(*args):
        outs = _eval_flat(closed.jaxpr, closed.consts, *args)
        return outs[0]

    with _quiet_plugin_imports():
        proto = jax2onnx.to_onnx(flat, specs, model_name=f"darswin_jax_{graph.metadata['model']}", opset=ONNX_OPSET,
                                 input_names=graph.input_names, output_names=["depth"])  # fmt: skip
    import onnx

    onnx.save_model(proto, str(out))


class _quiet_plugin_imports:
    """jax2onnx logs a traceback for each of its plugins that fails to import on this JAX (dm_pix ones, unused here)
    and onnx_ir a warning per untyped shape constant: harmless, so silenced while converting."""

    _LOGGERS = ("jax2onnx", "onnx_ir")

    def __enter__(self):
        import logging

        self._levels = [logging.getLogger(n).level for n in self._LOGGERS]
        for n in self._LOGGERS:
            logging.getLogger(n).setLevel(logging.CRITICAL)

    def __exit__(self, *exc):
        import logging

        for n, level in zip(self._LOGGERS, self._levels, strict=True):
            logging.getLogger(n).setLevel(level)


def to_stablehlo(graph: ExportedGraph, out: pathlib.Path) -> None:
    """Write `graph` as a serialized `jax.export.Exported` (dynamic batch "B"): `jax.export.deserialize(bytes)
    .call(*inputs)` runs it with plain JAX."""
    exported = jax.export.export(jax.jit(graph.fn))(*_specs(graph))
    out.write_bytes(exported.serialize())


def describe(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata JSON written beside an exported artefact (<artefact>.json)."""
    meta = pathlib.Path(os.fspath(path) + ".json")
    if not meta.is_file():
        raise FileNotFoundError(f"{meta} does not exist: export the model with python -m darswin_jax.export")
    return json.loads(meta.read_text())


def export_run(workdir: str | os.PathLike, *, fmt: str, out: str | os.PathLike, lens: str | None = None,
               lens_input: str | None = None, step: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Export the depth run `workdir` (finished: its last step saved) to `out` in `fmt` ("onnx" or "stablehlo") and
    its metadata to <out>.json. → the metadata (with "artefact" and "bytes")."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if (lens is None) == (lens_input is None):
        raise ValueError("give the lens: either --lens SPEC (baked in) or --lens-input FAMILY (an input)")
    path = resolve_workdir(workdir)
    require_depth_run(path)
    state = train_state(path)
    if state != "done" and step is None:
        run = load_run_config(path)
        why = "no checkpoint yet" if state == "new" else "its last checkpoint is short of"
        raise ValueError(
            f"{path} is not a finished run ({why} its {run.steps} steps): finish it with train.py --resume "
            f"--workdir {path}, or pass --step to export a checkpoint anyway"
        )
    if lens_input is not None:
        _lens_family(lens_input)
    if lens is not None:
        lens_text.lens_from_spec(lens).check(_model_fov(path))
    out = pathlib.Path(out)
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out {out}: folder {out.parent} does not exist")
    model, config, run, step = load_run(path, step=step)
    graph = graph_function(model, run.model, config, lens=lens, lens_input=lens_input)
    (to_onnx if fmt == "onnx" else to_stablehlo)(graph, out)
    meta = {**graph.metadata, "format": fmt, "run": str(path), "step": step, "config": run.config,
            "overrides": run.overrides}  # fmt: skip
    if fmt == "onnx":
        meta["onnx_opset"] = ONNX_OPSET
    pathlib.Path(os.fspath(out) + ".json").write_text(json.dumps(meta, indent=2) + "\n")
    return {**meta, "artefact": str(out), "bytes": out.stat().st_size}


def _model_fov(path: pathlib.Path) -> float:
    run = load_run_config(path)
    return float(getattr(model_config(run.model, run.config, run.overrides), "fov_deg", lens_mod.DEFAULT_FOV_DEG))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m darswin_jax.export",
        description="Export a finished depth run as an ONNX graph or a StableHLO module (normalised image [+ lens] "
        "→ depth in metres), with <out>.json describing its inputs. docs/model.md#export.",
    )
    p.add_argument("run", help="the run folder")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True, help="the artefact's path (its metadata goes to <out>.json)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--lens", metavar="SPEC", help=f"bake this lens in: {lens_text.LENS_SPEC_HELP}")
    which.add_argument(
        "--lens-input", metavar="FAMILY", help="take the lens as inputs, each parameter of FAMILY (unified, kb, "
        "unified-poly, theta-poly) a (B,) float32 input"
    )  # fmt: skip
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest, of a finished run)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        meta = export_run(args.run, fmt=args.format, out=args.out, lens=args.lens, lens_input=args.lens_input,
                          step=args.step)  # fmt: skip
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"python -m darswin_jax.export: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {meta['artefact']} ({meta['bytes'] / 2**20:.1f} MiB) and {meta['artefact']}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
