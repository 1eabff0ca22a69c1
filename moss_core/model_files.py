"""The moss model format on disk, and its one loader.

A folder holding ``config.json`` + ``model.safetensors``:

    moss build --out DIR             config.json = MossConfig
    RUN_DIR/final, checkpoints/step-N config.json = {"model": MossConfig, "processor": ..., "recipe": ...}

Keys separate the parts: ``expert.`` (the action expert, loadable from a GR00T / pi0
checkpoint), ``streams.<modality>.`` (one per physical stream), ``backbone.`` and, for the
single-stream baseline, ``single.``.  Both files are written atomically (``moss_core.io``).

Every reader of the format goes through here: ``load_model`` (a saved model, checkpoint or
run folder -> MossModel), ``read_model_files`` (the same, with the raw config: ``MossPolicy``
takes its normalisation statistics from it) and ``load_parts`` (only some prefixes, e.g. a
base run's ``expert.`` and ``backbone.`` for ``init_from``).  A run folder resolves to its
``final/``, else its latest step checkpoint (``moss_core.recipe.checkpoint``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import torch
from safetensors.torch import save_file

from moss_core.builder import build_from_config
from moss_core.io import CheckpointError, atomic_path, atomic_write_text
from moss_core.model import MossConfig, MossModel
from moss_core.recipe.checkpoint import read_checkpoint, resolve_checkpoint
from moss_core.recipe.checkpoint import read_config as read_checkpoint_config

CONFIG_NAME, WEIGHTS_NAME = "config.json", "model.safetensors"


@dataclass(frozen=True)
class ModelFiles:
    """One model folder read from disk."""

    folder: Path  # the resolved folder (a run dir's final/ or latest step checkpoint)
    config: dict[str, Any]  # config.json as stored (a MossConfig dict, or a run checkpoint's {"model": ...})
    state: dict[str, torch.Tensor]  # model.safetensors

    @property
    def model_config(self) -> MossConfig:
        return MossConfig.from_dict(self.config.get("model", self.config))


# -- writing ------------------------------------------------------------------------------------
def save_state_dict(state: dict[str, torch.Tensor], path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(tmp), metadata=metadata)
    return Path(path)


def save_model(model: MossModel, out_dir: str | Path) -> Path:
    """Write ``out_dir/config.json`` + ``out_dir/model.safetensors``; -> out_dir."""
    out = Path(out_dir)
    save_state_dict(model.state_dict(), out / WEIGHTS_NAME, {"format": "moss", "expert": model.config.expert})
    atomic_write_text(out / CONFIG_NAME, model.config.to_json())
    return out


# -- reading ------------------------------------------------------------------------------------
def model_folder(path: str | Path) -> Path:
    """A model folder, run checkpoint, or run dir (-> final/, else the latest step) -> the folder to read."""
    p = Path(path)
    if p.is_file() and p.name == CONFIG_NAME:
        p = p.parent
    return resolve_checkpoint(p)


def read_config(path: str | Path) -> MossConfig:
    """The MossConfig of a model folder, run checkpoint or run dir (config.json only; no weights read)."""
    data = read_checkpoint_config(model_folder(path))
    return MossConfig.from_dict(data.get("model", data))


def read_model_files(path: str | Path, map_location: str = "cpu") -> ModelFiles:
    """Both files of a model folder, run checkpoint or run dir; a corrupt, truncated or non-finite
    file is refused by name (``moss_core.recipe.checkpoint.read_checkpoint`` checks the bytes)."""
    state, config, folder = read_checkpoint(model_folder(path), map_location)
    return ModelFiles(folder, config, state)


def load_model_files(files: ModelFiles, fused_streams: bool | None = None) -> MossModel:
    """Rebuild the model of ``files`` from its config and load every tensor (strict).
    ``fused_streams`` overrides the saved path choice (None keeps it; the weights are the same)."""
    model = build_from_config(files.model_config, own_tensors=True)  # every tensor comes from the file
    if fused_streams is not None:
        model.use_fused_streams(fused_streams)
    missing, unexpected = model.load_state_dict(files.state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{files.folder / WEIGHTS_NAME} does not match its config: missing {sorted(missing)[:8]}"
            f"{'...' if len(missing) > 8 else ''}, unexpected {sorted(unexpected)[:8]}"
        )
    return model


def load_model(path: str | Path, map_location: str = "cpu", fused_streams: bool | None = None) -> MossModel:
    """A model folder, run checkpoint or run dir -> the MossModel it holds (strict: every key must match);
    ``fused_streams`` as in ``load_model_files``."""
    return load_model_files(read_model_files(path, map_location), fused_streams)


def load_parts(model: torch.nn.Module, path: str | Path, prefixes: Iterable[str]) -> list[str]:
    """Load only the tensors under ``prefixes`` (e.g. a base run's ``expert.``, ``backbone.``) into ``model``.

    Every tensor of ``model`` under those prefixes must be in the file with the same shape;
    the rest of ``model`` is left as it is.  -> the loaded keys, sorted.
    """
    prefixes = tuple(prefixes)
    files = read_model_files(path)
    own = model.state_dict()
    take = {k: v for k, v in files.state.items() if k.startswith(prefixes)}
    missing = [k for k in own if k.startswith(prefixes) and k not in take]
    parts = "/".join(p.rstrip(".") for p in prefixes)
    if missing:
        raise CheckpointError(f"{files.folder}: lacks {len(missing)} {parts} tensors, e.g. {missing[:4]}")
    bad = [k for k in take if k in own and own[k].shape != take[k].shape]
    if bad:
        k = bad[0]
        raise CheckpointError(
            f"{files.folder}: tensor '{k}' has shape {list(take[k].shape)}, this model {list(own[k].shape)} "
            "(different expert size or embodiment?)"
        )
    model.load_state_dict({k: v for k, v in take.items() if k in own}, strict=False)
    return sorted(take)
