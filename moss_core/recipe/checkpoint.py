"""Run checkpoints: written whole into a temp dir, then renamed, so none is ever half there.

    RUN_DIR/checkpoints/step-000500/
        model.safetensors   state dict (expert., streams.<m>., backbone., single.)
        config.json         {"model": MossConfig, "processor": Normalizer, "recipe": Recipe,
                             "data": {...}, "train": {"step", "stage", "stage_step"}}
        train_state.pt      optimizer + scheduler state of the current stage, torch RNG state
    RUN_DIR/final -> the last checkpoint's contents (what MossPolicy and `moss eval` take)

``config.json`` carries the model config under "model", so ``moss_core.weights.load_model``
reads a checkpoint directory as it reads a saved model.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

WEIGHTS, CONFIG, STATE = "model.safetensors", "config.json", "train_state.pt"
STEP_DIR = re.compile(r"^step-(\d+)$")


class CheckpointError(ValueError):
    pass


def _replace_dir(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` onto ``final``; an existing ``final`` is moved aside first, then removed."""
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    if old.exists():
        shutil.rmtree(old)


def write_checkpoint(run_dir: Path, name: str, state_dict: dict[str, torch.Tensor], config: dict[str, Any],
                     train_state: dict[str, Any] | None) -> Path:
    """Write RUN_DIR/checkpoints/<name> (or RUN_DIR/<name> for "final") atomically."""
    parent = run_dir if name == "final" else run_dir / "checkpoints"
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    save_file({k: v.detach().contiguous().cpu() for k, v in state_dict.items()}, str(tmp / WEIGHTS),
              metadata={"format": "moss", "expert": str(config.get("model", {}).get("expert", ""))})
    (tmp / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    if train_state is not None:
        torch.save(train_state, tmp / STATE)
    final = parent / name
    _replace_dir(tmp, final)
    return final


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """[(step, dir)] of complete step checkpoints, by step."""
    out = []
    for p in (run_dir / "checkpoints").glob("step-*"):
        m = STEP_DIR.match(p.name)
        if m and (p / WEIGHTS).is_file() and (p / CONFIG).is_file():
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest_checkpoint(run_dir: Path) -> Path | None:
    cks = list_checkpoints(run_dir)
    return cks[-1][1] if cks else None


def resolve_checkpoint(path: str | Path) -> Path:
    """A run dir (-> its final/, else its latest step checkpoint) or a checkpoint dir itself."""
    p = Path(path)
    if (p / WEIGHTS).is_file() and (p / CONFIG).is_file():
        return p
    if (p / "final" / WEIGHTS).is_file():
        return p / "final"
    latest = latest_checkpoint(p)
    if latest is not None:
        return latest
    raise CheckpointError(f"{p} holds no checkpoint (need {WEIGHTS} + {CONFIG}, a final/ or checkpoints/step-*/)")


def read_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, Any], Path]:
    ck = resolve_checkpoint(path)
    return load_file(str(ck / WEIGHTS), device=map_location), json.loads((ck / CONFIG).read_text()), ck


def read_train_state(ck: Path) -> dict[str, Any]:
    if not (ck / STATE).is_file():
        raise CheckpointError(f"{ck} has no {STATE}; it cannot be resumed from")
    return torch.load(ck / STATE, map_location="cpu", weights_only=False)
