"""A MoSS model on disk: ``config.json`` (MossConfig) + ``model.safetensors``.

Keys separate the parts: ``expert.`` (the action expert, loadable from a GR00T / pi0
checkpoint), ``streams.<modality>.`` (one per physical stream), ``backbone.`` and, for the
single-stream baseline, ``single.``.  Both files are written to a temporary name and renamed,
so a crash never leaves a half-written model behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

CONFIG_NAME, WEIGHTS_NAME = "config.json", "model.safetensors"


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_state_dict(state: dict[str, torch.Tensor], path: Path, metadata: dict[str, str] | None = None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(tmp), metadata=metadata)
    os.replace(tmp, path)


def save_model(model, out_dir) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_state_dict(model.state_dict(), out / WEIGHTS_NAME, {"format": "moss", "expert": model.config.expert})
    atomic_write_text(out / CONFIG_NAME, model.config.to_json())
    return out


def read_config(path) -> "MossConfig":
    from moss_core.model import MossConfig

    p = Path(path)
    cfg_file = p / CONFIG_NAME if p.is_dir() else p
    if not cfg_file.is_file():
        raise FileNotFoundError(f"no {CONFIG_NAME} in {p}")
    data = json.loads(cfg_file.read_text())
    return MossConfig.from_dict(data.get("model", data))


def load_model(path, map_location: str = "cpu", fused_streams: bool | None = None):
    """Rebuild from config.json and load model.safetensors (strict: every key must match).
    fused_streams: override the saved path choice (None keeps it; the weights are the same)."""
    import dataclasses

    from moss_core.builder import build_from_config

    p = Path(path)
    config = read_config(p)
    if fused_streams is not None:
        config = dataclasses.replace(config, fused_streams=bool(fused_streams))
    model = build_from_config(config)
    state = load_file(str(p / WEIGHTS_NAME), device=map_location)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{p / WEIGHTS_NAME} does not match its config: missing {sorted(missing)[:8]}"
            f"{'...' if len(missing) > 8 else ''}, unexpected {sorted(unexpected)[:8]}"
        )
    return model
