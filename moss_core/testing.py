"""Conformance checks for plugin authors: the gymnasium ``check_env`` of moss, core side.

    from moss_core.testing import check_modality
    check_modality(my_spec)          # raises one AssertionError naming what is wrong

:func:`check_modality` builds the spec's encoder and prediction head the way a physical
stream does (``spec.make_encoder(D, H)``, ``spec.make_head(D, H)``) and runs them on a small
random batch.  Axis alphabet: B batch, H window length (the expert's horizon), T encoder
tokens (H when the encoder keeps one token per step), D the expert's width, d the
modality's channels (``spec.dim``).

It checks, in order, and stops at the first problem:

* the spec's own fields: ``dim``, ``channel_names`` (one distinct name per channel),
  ``units`` (a string; ``"N | N m"`` splits the channels into equal blocks, one unit each),
  ``normalization`` (``mean_std``, ``min_max``, ``identity``) and ``range`` when the spec has
  one (low < high per channel; see :func:`reading_bounds`);
* the registry: a spec registered under ``moss.modalities`` is registered under its own
  ``spec.name`` (the name is also the dataset key ``observation.<name>``);
* the encoder: past window ``[B, H, d] -> tokens [B, T, D]``, float, finite, depends on its
  input, no mixing across the batch, gradients reach its parameters;
* the head: future tokens ``[B, H, D] -> velocity [B, H, d]``, with the same properties.

The simulator side (an adapter reading the modality in a real robosuite episode) is
``moss_plugins.sim.testing.check_sensor_adapter``; this module imports no simulator.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from moss_core.specs import ModalitySpec

NORMALIZATIONS = ("mean_std", "min_max", "identity")
# (width D, horizon H) pairs the encoder and head are built at: a small one, and the full
# GR00T N1.5 horizon with another width, so a size hard-coded in a module shows up.
CHECK_SIZES = ((32, 4), (48, 16))
BATCH = 3


def check_modality(spec: ModalitySpec, name: str | None = None) -> None:
    """Raise one ``AssertionError`` naming the modality, the field and expected vs got.

    spec: the ``ModalitySpec`` to check.
    name: the name it is (or will be) registered under; by default every name under which
          the registry holds this very object.
    """
    if not isinstance(spec, ModalitySpec):
        raise AssertionError(f"check_modality expects a ModalitySpec, got {type(spec).__name__}")
    who = f"modality '{spec.name}'"
    _check_fields(spec, who)
    _check_registry_name(spec, name, who)
    for width, horizon in CHECK_SIZES:
        _check_encoder(spec, who, width, horizon)
        _check_head(spec, who, width, horizon)


# -- fields ------------------------------------------------------------------------------
def _check_fields(spec: ModalitySpec, who: str) -> None:
    if not isinstance(spec.dim, int) or isinstance(spec.dim, bool) or spec.dim <= 0:
        raise AssertionError(f"{who}: dim must be a positive int, got {spec.dim!r}")
    if spec.channel_names is not None:
        names = tuple(spec.channel_names)
        if len(names) != spec.dim:
            raise AssertionError(f"{who}: channel_names: expected {spec.dim} (dim), got {len(names)}")
        if not all(isinstance(n, str) and n for n in names):
            raise AssertionError(f"{who}: channel_names must be non-empty strings, got {names!r}")
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise AssertionError(f"{who}: channel_names must be distinct, repeated: {', '.join(repeated)}")
    if not isinstance(spec.units, str):
        raise AssertionError(f"{who}: units must be a string, got {spec.units!r}")
    blocks = unit_blocks(spec.units)
    if spec.dim % len(blocks):
        raise AssertionError(
            f"{who}: units '{spec.units}' name {len(blocks)} blocks of channels, which do not split dim {spec.dim} evenly"
        )
    if spec.normalization not in NORMALIZATIONS:
        raise AssertionError(
            f"{who}: normalization: expected one of {', '.join(NORMALIZATIONS)}, got {spec.normalization!r}"
        )
    reading_bounds(spec)  # raises AssertionError on a malformed range
    declared = getattr(getattr(spec, "range", None), "units", None)
    if isinstance(declared, str) and declared and spec.units and declared != spec.units:
        raise AssertionError(f"{who}: range.units: expected '{spec.units}' (spec.units), got '{declared}'")


def unit_blocks(units: str) -> list[str]:
    """``"N | N m"`` -> ``["N", "N m"]``: equal blocks of channels, one unit each (``""`` -> one block)."""
    return [u.strip() for u in units.split("|")]


def reading_bounds(spec: ModalitySpec) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-channel ``(low [d], high [d])`` from ``spec.range``, or None when it declares none.

    ``range`` is read with ``getattr`` so this works with specs that have no such field.
    Accepted forms: a ``SensorRange`` (anything with ``saturation``: each channel clips at
    +-saturation), an object with ``low``/``high`` attributes, a ``(low, high)`` pair, or one
    number ``s`` (+-s); each bound a number or one number per channel.  A malformed range
    raises ``AssertionError`` naming it.
    """
    declared = getattr(spec, "range", None)
    if declared is None:
        return None
    who = f"modality '{spec.name}': range"
    if hasattr(declared, "saturation"):  # moss_core.specs.SensorRange: each channel clips at +-saturation
        saturation = np.abs(_per_channel(declared.saturation, spec.dim, f"{who}.saturation"))
        low, high = -saturation, saturation
    elif hasattr(declared, "low") and hasattr(declared, "high"):
        low, high = declared.low, declared.high
    elif isinstance(declared, (int, float)) and not isinstance(declared, bool):
        low, high = -abs(declared), abs(declared)
    elif isinstance(declared, Sequence) and not isinstance(declared, str) and len(declared) == 2:
        low, high = declared
    else:
        raise AssertionError(
            f"{who}: expected a SensorRange, (low, high), an object with low/high, or one number; got {declared!r}"
        )
    bounds = [_per_channel(value, spec.dim, f"{who}.{label}") for label, value in (("low", low), ("high", high))]
    low_arr, high_arr = bounds
    bad = np.flatnonzero(low_arr >= high_arr)
    if bad.size:
        c = int(bad[0])
        raise AssertionError(f"{who}: channel {c} has low {low_arr[c]:g} >= high {high_arr[c]:g}")
    return low_arr, high_arr


def _per_channel(value, dim: int, who: str) -> np.ndarray:
    """A number or ``dim`` numbers -> float64 ``[dim]``; anything else is an AssertionError naming ``who``."""
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (dim,)).copy()
    except (TypeError, ValueError):
        raise AssertionError(f"{who}: expected a number or {dim} numbers (dim), got {value!r}") from None
    if np.isnan(arr).any():
        raise AssertionError(f"{who}: NaN in {value!r}")
    return arr


# -- registry ----------------------------------------------------------------------------
def _check_registry_name(spec: ModalitySpec, name: str | None, who: str) -> None:
    if name is not None:
        registered = [name]
    else:
        from moss_core.registry import REGISTRY

        registered = [e.name for e in REGISTRY.entries("modalities") if e.obj is spec]
    for reg_name in registered:
        if reg_name != spec.name:
            raise AssertionError(
                f"{who}: registered as '{reg_name}' but spec.name is '{spec.name}'; the entry-point name must "
                f"equal spec.name (it is the dataset key observation.{spec.name})"
            )


# -- encoder and head --------------------------------------------------------------------
def _build(factory_name: str, make, who: str, args: str) -> nn.Module:
    try:
        module = make()
    except Exception as exc:
        raise AssertionError(f"{who}: {factory_name}({args}) raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(module, nn.Module):
        raise AssertionError(f"{who}: {factory_name}({args}): expected an nn.Module, got {type(module).__name__}")
    return module


def _run(module: nn.Module, x: Tensor, part: str, who: str) -> Tensor:
    try:
        out = module(x)
    except Exception as exc:
        raise AssertionError(f"{who}: {part} on input {_shape(x)} raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(out, Tensor):
        raise AssertionError(f"{who}: {part} output: expected a Tensor, got {type(out).__name__}")
    return out


def _shape(t: Tensor) -> str:
    return "[" + ", ".join(str(s) for s in t.shape) + "]"


def _check_module(module: nn.Module, x: Tensor, expect, layout: str, part: str, who: str) -> None:
    """Shape, dtype, finiteness, input dependence, batch independence and gradients of ``module(x)``.

    expect(out) -> True when out's shape is right; layout names it ("[B, T, D] = [3, T, 32]").
    """
    module.train()
    out = _run(module, x, part, who)
    if not expect(out):
        raise AssertionError(f"{who}: {part} output: expected shape {layout}, got {_shape(out)}")
    if not out.is_floating_point():
        raise AssertionError(f"{who}: {part} output: expected a float tensor, got {out.dtype}")
    if not torch.isfinite(out).all():
        raise AssertionError(f"{who}: {part} output is not finite on a finite input {_shape(x)}")
    params = [p for p in module.parameters() if p.requires_grad]
    if not params:
        raise AssertionError(f"{who}: {part} has no trainable parameters; a stream must be able to learn it")
    module.zero_grad(set_to_none=True)
    out.square().mean().backward()
    if not any(p.grad is not None and p.grad.abs().sum() > 0 for p in params):
        raise AssertionError(f"{who}: {part}: no gradient reaches its parameters")
    module.zero_grad(set_to_none=True)
    module.eval()
    with torch.no_grad():
        ref = module(x)
        moved = module(x + torch.randn_like(x))
        if torch.allclose(ref, moved):
            raise AssertionError(f"{who}: {part} output does not depend on its input {_shape(x)}")
        alone = module(x[:1])
        if alone.shape != ref[:1].shape or not torch.allclose(alone, ref[:1], rtol=1e-4, atol=1e-5):
            raise AssertionError(
                f"{who}: {part} mixes the batch: sample 0 alone gives another output than sample 0 in a batch of {x.shape[0]}"
            )


def _check_encoder(spec: ModalitySpec, who: str, width: int, horizon: int) -> None:
    d = spec.dim
    args = f"dim={d}, width={width}, horizon={horizon}"
    encoder = _build("encoder", lambda: spec.make_encoder(width, horizon), who, args)
    past = torch.randn(BATCH, horizon, d, generator=torch.Generator().manual_seed(0))

    def expect(out: Tensor) -> bool:
        return out.dim() == 3 and out.shape[0] == BATCH and out.shape[1] >= 1 and out.shape[2] == width

    layout = f"[B, T, D] = [{BATCH}, T, {width}] (past window [B, H, d] = [{BATCH}, {horizon}, {d}], {args})"
    _check_module(encoder, past, expect, layout, "encoder", who)


def _check_head(spec: ModalitySpec, who: str, width: int, horizon: int) -> None:
    d = spec.dim
    args = f"width={width}, dim={d}, horizon={horizon}"
    head = _build("head", lambda: spec.make_head(width, horizon), who, args)
    tokens = torch.randn(BATCH, horizon, width, generator=torch.Generator().manual_seed(1))
    want = (BATCH, horizon, d)

    def expect(out: Tensor) -> bool:
        return tuple(out.shape) == want

    layout = f"[B, H, d] = [{BATCH}, {horizon}, {d}] (tokens [B, H, D] = [{BATCH}, {horizon}, {width}], {args})"
    _check_module(head, tokens, expect, layout, "head", who)


__all__ = ["check_modality", "reading_bounds", "unit_blocks"]
