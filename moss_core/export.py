"""Export a trained MoSS policy's action expert back to the released layout it came from.

    export_expert("runs/r1", "out/")       # a run dir (its final/, else latest step) or a model dir

The expert's tensors (``expert.*`` of the MoSS state dict) are written with the expert's own
``save_checkpoint``: GR00T N1.5 as Isaac-GR00T's action head (``action_head.*`` or, when the run
started from a LeRobot checkpoint, ``_groot_model.action_head.*``) + ``config.json`` with its
``action_head_cfg``; pi0 in LeRobot's layout (the language-model layout of the checkpoint it
started from) + its PI0Config.  The result loads with ``--weights`` / ``weights=`` again, bit
for bit.  Streams are not part of a released checkpoint and are not written; the backbone only
where it is part of the released VLA (below).

Hook for a whole VLA: when the policy's backbone class has ``export_released(tensors, layout)``
(pi0's ``paligemma`` backbone: vision tower, projector, token embedding), it maps the run's
``backbone.*`` tensors ({name: tensor}, prefix removed) to the released checkpoint's keys in the
layout the expert is written in, and the expert's ``save_checkpoint(..., extra=...)`` writes them
into the same files: one ``model.safetensors`` (or one set of shards) that the whole loader
(``PI0.from_checkpoint`` + ``PaliGemmaBackbone(weights=...)``) reads back bit for bit.  The
backbone is not rebuilt for this (its tokenizer and original checkpoint need not exist any more).
"""

from __future__ import annotations

import inspect
import os
from pathlib import Path

import torch

from moss_core.io import CheckpointError


def export_expert(run_or_model: str | os.PathLike, out: str | os.PathLike, max_shard_bytes: int | None = None) -> Path:
    """A run dir / checkpoint dir / saved model -> the expert in its released layout in ``out``.
    -> ``out``.  Raises CheckpointError when the folder holds no moss checkpoint or its
    expert has no released layout."""
    from moss_core.model_files import read_model_files
    from moss_core.registry import REGISTRY

    files = read_model_files(run_or_model)  # the one reader of the moss model format
    state, config, ck, model_cfg = files.state, files.config, files.folder, files.model_config
    expert_cls = REGISTRY.get("experts", model_cfg.expert)
    if not hasattr(expert_cls, "save_checkpoint"):
        raise CheckpointError(f"expert '{model_cfg.expert}' has no released layout to export to (no save_checkpoint)")
    with torch.device("meta"):
        expert = expert_cls.from_size(model_cfg.size, **model_cfg.expert_overrides)
    expert = expert.to_empty(device="cpu")
    tensors = {k[len("expert."):]: v for k, v in state.items() if k.startswith("expert.")}
    own = expert.state_dict()
    missing = sorted(set(own) - set(tensors))
    if missing:
        raise CheckpointError(f"{ck}: lacks expert tensor(s) expert.{missing[0]} (and {len(missing) - 1} more)")
    for k, v in tensors.items():
        if k in own and own[k].shape != v.shape:
            raise CheckpointError(f"{ck}: tensor expert.{k} has shape {list(v.shape)}, its config needs {list(own[k].shape)}")
    expert = expert.to(next(iter(tensors.values())).dtype)
    expert.load_state_dict(tensors, strict=True)
    layout = (config.get("weights") or {}).get("layout") or {}
    out = Path(out)
    kwargs = {"max_shard_bytes": max_shard_bytes}
    if "prefix" in layout:
        kwargs["prefix"] = layout["prefix"]
    if "layout" in layout:
        kwargs["layout"] = layout["layout"]
    backbone_cls = REGISTRY.get("backbones", model_cfg.backbone)
    if hasattr(backbone_cls, "export_released"):  # a whole VLA (pi0 + PaliGemma): its vision half too
        if "extra" not in inspect.signature(expert.save_checkpoint).parameters:
            raise CheckpointError(f"backbone '{model_cfg.backbone}' exports released tensors, but expert "
                                  f"'{model_cfg.expert}' cannot write them beside its own (save_checkpoint has no extra=)")
        own_backbone = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
        if not own_backbone:
            raise CheckpointError(f"{ck}: holds no backbone.* tensors to export for backbone '{model_cfg.backbone}'")
        kwargs["extra"] = backbone_cls.export_released(own_backbone, layout)
    expert.save_checkpoint(out, **kwargs)
    return out
