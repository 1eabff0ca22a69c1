"""A run folder's state: checkpoints written whole, read back with nothing executed from data.

    RUN_DIR/checkpoints/step-000500/
        model.safetensors        state dict (expert., streams.<m>., backbone., single.)
        config.json              {"model": MossConfig, "processor": Normalizer, "recipe": Recipe,
                                  "data": {...}, "train": {"step", "stage"},
                                  "weights_sha256": digest of model.safetensors}
        train_state.safetensors  every tensor of the optimiser/scheduler/RNG state
        train_state.json         the rest of that state, tensors replaced by {"__tensor__": name}
    RUN_DIR/final -> the last checkpoint's contents (what MossPolicy and `moss eval` take)

No pickle is ever read: run state is safetensors + JSON.  A run folder from before this
format (``train_state.pt``) still resumes, through ``torch.load(weights_only=True)``, which
refuses any pickle that would build an object or call a function (a crafted file fails with
one line naming it).  Weights are checked on every read: the digest recorded at write time,
and that every tensor is finite, so a corrupted or diverged checkpoint is refused by name.

``config.json`` carries the model config under "model", so ``moss_core.model_files.load_model``
reads a checkpoint directory as it reads a saved model.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from moss_core.io import CheckpointError, atomic_dir

WEIGHTS, CONFIG = "model.safetensors", "config.json"
STATE_TENSORS, STATE_JSON = "train_state.safetensors", "train_state.json"
LEGACY_STATE = "train_state.pt"  # run folders written before the safetensors + JSON format
STATE = STATE_JSON  # the file whose presence marks a resumable checkpoint
STEP_DIR = re.compile(r"^step-(\d+)$")
DIGEST_KEY = "weights_sha256"


# ---------------------------------------------------------------------------------------------
# run state <-> (tensors, JSON)
# ---------------------------------------------------------------------------------------------
def _encode(obj: Any, tensors: dict[str, torch.Tensor], path: str) -> Any:
    """Nested state (dict/list/tuple/tensor/scalar) -> JSON value; tensors go to ``tensors``."""
    if torch.is_tensor(obj):
        name = path or "root"
        tensors[name] = obj.detach().contiguous().cpu().clone()
        return {"__tensor__": name}
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            return {"__dict__": {k: _encode(v, tensors, f"{path}.{k}") for k, v in obj.items()}}
        if all(isinstance(k, int) and not isinstance(k, bool) for k in obj):
            return {"__int_dict__": {str(k): _encode(v, tensors, f"{path}.{k}") for k, v in obj.items()}}
        raise CheckpointError(f"run state at '{path}': dict keys must be all str or all int")
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{path}.{i}") for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise CheckpointError(f"run state at '{path}': cannot store a {type(obj).__name__} (only tensors, "
                          "numbers, strings, lists, tuples and dicts)")


def _decode(obj: Any, tensors: dict[str, torch.Tensor], where: Path) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors, where) for v in obj]
    if isinstance(obj, dict):
        if len(obj) != 1:
            raise CheckpointError(f"{where}: malformed run state (an object with keys {sorted(obj)[:4]})")
        (tag, val), = obj.items()
        if tag == "__tensor__":
            if val not in tensors:
                raise CheckpointError(f"{where}: run state refers to tensor '{val}' missing from {STATE_TENSORS}")
            return tensors[val]
        if tag == "__dict__":
            return {k: _decode(v, tensors, where) for k, v in val.items()}
        if tag == "__int_dict__":
            return {int(k): _decode(v, tensors, where) for k, v in val.items()}
        if tag == "__tuple__":
            return tuple(_decode(v, tensors, where) for v in val)
        raise CheckpointError(f"{where}: malformed run state (unknown tag '{tag}')")
    return obj


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def write_checkpoint(run_dir: Path, name: str, state_dict: dict[str, torch.Tensor], config: dict[str, Any],
                     train_state: dict[str, Any] | None) -> Path:
    """Write RUN_DIR/checkpoints/<name> (or RUN_DIR/<name> for "final") atomically (one folder rename)."""
    parent = run_dir if name == "final" else run_dir / "checkpoints"
    final = parent / name
    with atomic_dir(final) as tmp:
        _save_tensors({k: v.detach().contiguous().cpu() for k, v in state_dict.items()}, tmp / WEIGHTS, final,
                      metadata={"format": "moss", "expert": str(config.get("model", {}).get("expert", ""))})
        config = {**config, DIGEST_KEY: _sha256(tmp / WEIGHTS)}
        (tmp / CONFIG).write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
        if train_state is not None:
            tensors: dict[str, torch.Tensor] = {}
            tree = _encode(train_state, tensors, "")
            _save_tensors(tensors, tmp / STATE_TENSORS, final)
            (tmp / STATE_JSON).write_text(json.dumps(tree) + "\n")
    return final


def _save_tensors(tensors: dict[str, torch.Tensor], path: Path, final: Path, metadata: dict[str, str] | None = None
                  ) -> None:
    """save_file, with a write failure (full disk, I/O error) as one CheckpointError naming the checkpoint."""
    try:
        save_file(tensors, str(path), metadata=metadata)
    except SafetensorError as exc:
        raise CheckpointError(f"cannot write {final / path.name}: {str(exc).splitlines()[0]}") from None


def prune_checkpoints(run_dir: Path, keep: int) -> list[Path]:
    """Remove all but the newest ``keep`` step checkpoints; -> the removed folders."""
    removed = []
    for _, p in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """[(step, dir)] of step checkpoints whose files are all there, by step (contents unchecked)."""
    out = []
    for p in (Path(run_dir) / "checkpoints").glob("step-*"):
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


def read_config(ck: Path) -> dict[str, Any]:
    try:
        config = json.loads((ck / CONFIG).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{ck / CONFIG} is unreadable ({type(exc).__name__}: {exc})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{ck / CONFIG} does not hold a JSON object")
    return config


def check_finite_weights(state: dict[str, torch.Tensor], where: Path) -> None:
    """Every floating tensor finite, else a CheckpointError naming the first bad tensor."""
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{where}: tensor '{bad[0]}' holds NaN/inf ({len(bad)} of {len(state)} tensors "
                              "non-finite); the weights are corrupt or the run diverged")


def read_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[dict[str, torch.Tensor], dict[str, Any], Path]:
    """-> (state dict, config, checkpoint dir); a corrupt, truncated or non-finite checkpoint is refused by name."""
    ck = resolve_checkpoint(path)
    config = read_config(ck)
    digest = config.get(DIGEST_KEY)
    if digest is not None and _sha256(ck / WEIGHTS) != digest:
        raise CheckpointError(f"{ck / WEIGHTS} is corrupt: its contents differ from what was written "
                              f"(sha256 mismatch with {CONFIG})")
    try:
        state = load_file(str(ck / WEIGHTS), device=map_location)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{ck / WEIGHTS} is unreadable (truncated or not safetensors: {exc})") from None
    check_finite_weights(state, ck / WEIGHTS)
    return state, config, ck


def read_train_state(ck: Path) -> dict[str, Any]:
    """Optimiser, scheduler and RNG state of a step checkpoint; never unpickles anything but tensors."""
    ck = Path(ck)
    if (ck / STATE_JSON).is_file():
        try:
            tree = json.loads((ck / STATE_JSON).read_text())
            tensors = load_file(str(ck / STATE_TENSORS)) if (ck / STATE_TENSORS).is_file() else {}
        except (SafetensorError, OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{ck}: run state ({STATE_JSON} / {STATE_TENSORS}) is unreadable: {exc}") from None
        return _decode(tree, tensors, ck / STATE_JSON)
    if (ck / LEGACY_STATE).is_file():
        try:
            state = torch.load(ck / LEGACY_STATE, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, TypeError,
                AttributeError) as exc:  # UnpicklingError: a crafted pickle; RuntimeError: a torn zip
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CheckpointError(f"{ck / LEGACY_STATE} is not plain run state and was not loaded "
                                  f"(only tensors, numbers and containers are read): {first}") from None
        if not isinstance(state, dict) or "step" not in state:
            raise CheckpointError(f"{ck / LEGACY_STATE} does not hold a run state (no 'step')")
        return state
    raise CheckpointError(f"{ck} has no {STATE_JSON} (or legacy {LEGACY_STATE}); it cannot be resumed from")
