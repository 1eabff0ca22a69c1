"""LeRobot pi0 checkpoint tensors <-> the ``paligemma`` backbone's parameters.

The backbone's parameter names follow transformers' PaliGemma, so the mapping is a prefix
per part.  LeRobot's ``PI0Policy`` state dict writes the PaliGemma half under
``model.paligemma_with_expert.paligemma.`` in one of two layouts, after the transformers
version that saved it (the same two the expert's loader reads for the language model):

    backbone parameter                      "model_language_model" (>= 4.52)   "language_model_model" (older)
    vision_tower.vision_model.<rest>        <PG>model.vision_tower.vision_model.<rest>   <PG>vision_tower.vision_model.<rest>
    multi_modal_projector.linear.<w|b>      <PG>model.multi_modal_projector.linear.<w|b>  <PG>multi_modal_projector.linear.<w|b>
    embed_tokens.weight                     <PG>model.language_model.embed_tokens.weight  <PG>language_model.model.embed_tokens.weight

with <PG> = ``model.paligemma_with_expert.paligemma.``.  Keys saved without the policy's
leading ``model.`` are accepted, and so is SigLIP one level flatter (``vision_tower.<rest>``,
as transformers 5 names ``SiglipVisionModel``'s parameters, on either side).  The language-model layers, the expert and the projections
are the pi0 expert's (``PI0.from_checkpoint``); together the two loads leave nothing of a
pi0 checkpoint unread but the LM heads, which pi0 never runs (``lm_head`` is tied to the
embedding table in PaliGemma anyway).

SigLIP's size is read from shapes: width from the patch embedding [V, 3, p, p], depth from
the largest layer index, mlp from ``fc1``, image size from the position table [P, V]
(image_size = p * sqrt(P)).  The head count is not in any shape: SigLIP So400m (V = 1152)
has 16; for any other width ``vision={"num_heads": N}`` must say it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from moss_core.io import CheckpointError, resolve_safetensors
from moss_core.vlm.sizes import SiglipSize

PG = "model.paligemma_with_expert.paligemma."
LAYOUTS = {
    "model_language_model": {"vision_tower.": PG + "model.vision_tower.",
                             "multi_modal_projector.": PG + "model.multi_modal_projector.",
                             "embed_tokens.": PG + "model.language_model.embed_tokens."},
    "language_model_model": {"vision_tower.": PG + "vision_tower.",
                             "multi_modal_projector.": PG + "multi_modal_projector.",
                             "embed_tokens.": PG + "language_model.model.embed_tokens."},
}
DEFAULT_LAYOUT = "model_language_model"  # what transformers >= 4.52 writes (and pi0's expert loader's default)
SO400M_WIDTH, SO400M_HEADS = 1152, 16


@dataclass
class Checkpoint:
    """A (possibly sharded) safetensors checkpoint, read lazily: normalised key -> (file, stored key)."""

    path: Path
    where: dict[str, tuple[Path, str]]

    def shape(self, key: str) -> tuple[int, ...]:
        from safetensors import safe_open

        file, raw = self.where[key]
        with safe_open(file, framework="pt") as h:
            return tuple(h.get_slice(raw).get_shape())

    def get(self, key: str) -> torch.Tensor:
        from safetensors import safe_open

        file, raw = self.where[key]
        with safe_open(file, framework="pt") as h:
            return h.get_tensor(raw)


def open_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Index a checkpoint's tensors without reading them."""
    from safetensors import safe_open

    path = Path(path)
    where: dict[str, tuple[Path, str]] = {}
    for f in resolve_safetensors(path).files:
        with safe_open(f, framework="pt") as h:
            for k in h.keys():  # noqa: SIM118 (a safetensors handle, not a dict)
                where[_canonical(k)] = (f, k)
    return Checkpoint(path, where)


def _canonical(key: str) -> str:
    """The policy's leading ``model.`` restored; SigLIP under ``vision_tower.vision_model.`` (the
    nesting LeRobot's released checkpoints use; transformers 5 saves it one level flatter)."""
    if key.startswith("paligemma_with_expert."):
        key = "model." + key
    head, sep, rest = key.partition("vision_tower.")
    if sep and not rest.startswith("vision_model."):
        key = head + sep + "vision_model." + rest
    return key


def detect_layout(ckpt: Checkpoint) -> str:
    """Which PaliGemma layout holds the vision tower; an error naming both when neither or both."""
    found = [name for name, parts in LAYOUTS.items() if any(k.startswith(parts["vision_tower."]) for k in ckpt.where)]
    if len(found) != 1:
        what = "no" if not found else "both"
        expected = " or ".join(parts["vision_tower."] + "*" for parts in LAYOUTS.values())
        raise CheckpointError(f"pi0 checkpoint {ckpt.path} has {what} SigLIP vision tower layout(s); expected {expected}")
    return found[0]


def checkpoint_key(name: str, layout: str) -> str:
    """Backbone parameter name -> LeRobot pi0 key in ``layout``."""
    if layout not in LAYOUTS:
        raise CheckpointError(f"unknown PaliGemma layout '{layout}'; layouts: {', '.join(LAYOUTS)}")
    for ours, theirs in LAYOUTS[layout].items():
        if name.startswith(ours):
            return _canonical(theirs + name[len(ours):])
    raise CheckpointError(f"backbone parameter '{name}' has no LeRobot pi0 name (parts: {', '.join(LAYOUTS[layout])})")


def _need(ckpt: Checkpoint, key: str, why: str) -> tuple[int, ...]:
    if key not in ckpt.where:
        raise CheckpointError(f"pi0 checkpoint {ckpt.path} is missing {key} (needed for {why})")
    return ckpt.shape(key)


def embedding_width(ckpt: Checkpoint) -> int:
    """Dh, the token embedding width (the language model's)."""
    key = checkpoint_key("embed_tokens.weight", detect_layout(ckpt))
    return _need(ckpt, key, "the token embedding")[1]


def infer_sizes(ckpt: Checkpoint, base: SiglipSize, overrides: dict[str, Any]) -> tuple[SiglipSize, int, int]:
    """(SiglipSize, vocab_size, Dh) from tensor shapes; ``overrides`` fix what shapes cannot tell."""
    layout = detect_layout(ckpt)
    tower = LAYOUTS[layout]["vision_tower."] + "vision_model."
    V, _, p, _ = _need(ckpt, tower + "embeddings.patch_embedding.weight", "the SigLIP width and patch size")
    P = _need(ckpt, tower + "embeddings.position_embedding.weight", "the SigLIP image size")[0]
    side = math.isqrt(P)
    if side * side != P:
        raise CheckpointError(f"SigLIP position table has {P} rows, not a square grid of patches")
    pattern = re.compile(re.escape(tower) + r"encoder\.layers\.(\d+)\.")
    layers = {int(m.group(1)) for k in ckpt.where if (m := pattern.match(k))}
    if not layers:
        raise CheckpointError(f"pi0 checkpoint {ckpt.path} has no SigLIP layers under {tower}encoder.layers.*")
    mlp = _need(ckpt, tower + "encoder.layers.0.mlp.fc1.weight", "the SigLIP mlp width")[0]
    heads = overrides.get("num_heads")
    if heads is None:
        if V != SO400M_WIDTH:
            candidates = [n for n in range(1, V + 1) if V % n == 0 and V // n >= 8]
            raise CheckpointError(
                f"SigLIP width {V} does not say its head count; pass vision={{num_heads=N}} "
                f"(candidates: {', '.join(map(str, candidates))})")
        heads = SO400M_HEADS
    shapes = dict(width=V, depth=max(layers) + 1, mlp_dim=mlp, num_heads=heads, patch_size=p, image_size=side * p)
    clash = {k: (v, shapes[k]) for k, v in overrides.items() if k in shapes and k != "num_heads" and v != shapes[k]}
    if clash:
        k, (asked, found) = next(iter(clash.items()))
        raise CheckpointError(f"paligemma vision {k}={asked} disagrees with checkpoint {ckpt.path} ({found})")
    size = dataclasses.replace(base, **{**overrides, **shapes})
    vocab, width = _need(ckpt, LAYOUTS[layout]["embed_tokens."] + "weight", "the token embedding")
    return size, vocab, width


@dataclass
class BackboneLoadReport:
    """What a load read: the layout and how many tensors."""

    path: str
    layout: str
    loaded: int

    def summary(self) -> str:
        return f"paligemma backbone from {self.path}: {self.loaded} tensors loaded, layout '{self.layout}'"


def load_into(backbone: torch.nn.Module, ckpt: Checkpoint) -> BackboneLoadReport:
    """Copy every backbone parameter from ``ckpt``; CheckpointError lists missing tensors or names a
    tensor whose shape disagrees (both shapes).  Buffers (SigLIP's position ids) are not stored."""
    layout = detect_layout(ckpt)
    names = {name: checkpoint_key(name, layout) for name, _ in backbone.named_parameters()}
    missing = [key for key in names.values() if key not in ckpt.where]
    if missing:
        shown = ", ".join(missing[:5]) + (f" ... and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise CheckpointError(f"pi0 checkpoint {ckpt.path} is missing {len(missing)} backbone tensor(s): {shown}")
    params = dict(backbone.named_parameters())
    for name, key in names.items():
        if ckpt.shape(key) != tuple(params[name].shape):
            raise CheckpointError(f"pi0 tensor {key} has shape {list(ckpt.shape(key))}, the backbone needs "
                                  f"{list(params[name].shape)} (for {name})")
    with torch.no_grad():
        for name, param in params.items():
            param.copy_(ckpt.get(names[name]))
    return BackboneLoadReport(str(ckpt.path), layout, len(names))


def backbone_tensors(backbone: torch.nn.Module, layout: str = DEFAULT_LAYOUT) -> dict[str, torch.Tensor]:
    """The backbone's parameters under their LeRobot pi0 keys (for writing a whole pi0 checkpoint)."""
    return released_tensors(dict(backbone.named_parameters()), layout)


def released_tensors(named: dict[str, torch.Tensor], layout: str = DEFAULT_LAYOUT) -> dict[str, torch.Tensor]:
    """{backbone parameter name: tensor} (e.g. a MoSS state dict's ``backbone.*`` with the prefix
    removed) -> {LeRobot pi0 key: tensor}, the inverse of ``load_into``'s mapping; a name with
    no LeRobot key is a CheckpointError naming it."""
    return {checkpoint_key(n, layout): t.detach().cpu().contiguous() for n, t in named.items()}
