"""A lens as a short text, the command lines' `--lens SPEC`: `equidistant`, `equisolid`, `stereographic`,
`unified:XI`, `kb:K1,K2,K3,K4` (OpenCV's fisheye D), `unified-poly:XI,K1,K2` (MEI's radial part) or
`theta-poly:A2,A3,A4` (WoodScape's radial_poly over its k1), and back."""

from __future__ import annotations

import dataclasses
import math

from darswin_jax.lens import (
    Equidistant,
    Equisolid,
    KannalaBrandt,
    RadialLens,
    Stereographic,
    ThetaPolynomial,
    UnifiedLens,
    UnifiedPolynomial,
    host_lens,
)

__all__ = [
    "LENS_SPEC_HELP",
    "XI_FAMILIES",
    "lens_class",
    "lens_from_spec",
    "lens_spec",
    "spec_number",
    "split_lens_spec",
]

_SPEC_FAMILIES = {"equidistant": Equidistant, "equisolid": Equisolid, "stereographic": Stereographic}
# The families with parameters, in their fields' order.
_PARAM_FAMILIES = {
    "unified": UnifiedLens,
    "kb": KannalaBrandt,
    "unified-poly": UnifiedPolynomial,
    "theta-poly": ThetaPolynomial,
}
# The families whose first parameter is the unified model's ξ (>= 0).
XI_FAMILIES = ("unified", "unified-poly")
LENS_SPEC_HELP = (
    "equidistant, equisolid, stereographic, unified:XI, kb:K1,K2,K3,K4 (OpenCV fisheye D), unified-poly:XI,K1,K2 "
    "(MEI's radial part) or theta-poly:A2,A3,A4 (WoodScape's k2..k4 over k1)"
)


def split_lens_spec(spec: str) -> tuple[str, list[str]]:
    """`FAMILY[:A,B,...]` → (family, [A, B, ...]) with the family known and the count of parameters right (the
    parameters left as text); ValueError naming the problem otherwise."""
    text = str(spec).strip()
    family, _, args = text.partition(":")
    family = family.strip().lower()
    if family in _SPEC_FAMILIES:
        if args.strip():
            raise ValueError(f"lens {text!r}: {family} takes no parameters")
        return family, []
    if family not in _PARAM_FAMILIES:
        raise ValueError(f"unknown lens {text!r}; use {LENS_SPEC_HELP}")
    parts = [a.strip() for a in args.split(",")] if args.strip() else []
    want = len(dataclasses.fields(_PARAM_FAMILIES[family]))
    if len(parts) != want:
        raise ValueError(f"lens {text!r}: {family} takes {want} comma-separated number(s), got {len(parts)}")
    return family, parts


def spec_number(text: str, spec: str) -> float:
    """One parameter of a lens spec as a finite float (ValueError naming the spec)."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"lens {spec!r}: parameters must be numbers") from None
    if not math.isfinite(value):
        raise ValueError(f"lens {spec!r}: parameters must be finite")
    return value


def lens_class(family: str) -> type[RadialLens]:
    """The class of a spec family name (`split_lens_spec`'s first result)."""
    return {**_SPEC_FAMILIES, **_PARAM_FAMILIES}[family]


def lens_from_spec(spec: str) -> RadialLens:
    """One lens from its text (`LENS_SPEC_HELP`). ValueError naming the problem for anything else; the FOV is checked
    by the caller."""
    family, parts = split_lens_spec(spec)
    values = [spec_number(a, str(spec).strip()) for a in parts]
    if family in XI_FAMILIES and values[0] < 0:
        raise ValueError(f"lens {str(spec).strip()!r}: the unified model's xi must be >= 0")
    return lens_class(family)(*values)


def lens_spec(lens) -> str:
    """The text `lens_from_spec` reads back to the same lens (one concrete lens; repr'd floats round-trip)."""
    lens = host_lens(lens)
    for name, cls in _SPEC_FAMILIES.items():
        if type(lens) is cls:
            return name
    for name, cls in _PARAM_FAMILIES.items():
        if type(lens) is cls:
            return f"{name}:" + ",".join(repr(float(getattr(lens, f.name))) for f in dataclasses.fields(cls))
    raise ValueError(f"{type(lens).__name__} has no text form")
