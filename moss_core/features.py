"""Precompute a frozen backbone's h_t into a LeRobot dataset for the ``cached`` backbone.

``compute_features`` runs a registered backbone once over every committed frame and stores

    observation.vlm_features   float16 [S, Dh]   h_t of the frame (fp16: half the bytes)
    observation.vlm_mask       bool    [S]       its token mask

through ``moss_core.data.columns`` (streamed batch by batch, resumable per data file, info.json
last).  The stamp recorded with them names the backbone and a hash of its config *and*
weights (and of any file an option points to, e.g. the tokenizer), so features of another
backbone are never silently overwritten and a rerun of the same one resumes.

The backbone sees what training would give it, unnormalised: camera frames [B, 3, h, w] in
[0, 1] (only the cameras it uses are decoded), the task strings, ``observation.state`` and
``observation.environment_state`` [B, d] where stored.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from moss_core.data.columns import add_frame_columns
from moss_core.data.cells import DatasetError, column_to_numpy, decode_image
from moss_core.data.lerobot import LeRobotDataset

FEATURES_KEY = "observation.vlm_features"
MASK_KEY = "observation.vlm_mask"
NUMERIC_INPUTS = ("observation.state", "observation.environment_state")


def build_backbone(name: str, dataset: LeRobotDataset, options: Mapping[str, Any], dim: int | None = None,
                   embodiment: str | None = None, seed: int = 0):
    """The registered backbone ``name`` for this dataset: state width from the data, h_t width
    from ``dim``, else what the backbone's checkpoint fixes (``output_width``)."""
    from moss_core.builder import resolve_embodiment
    from moss_core.registry import REGISTRY

    cls = REGISTRY.get("backbones", name)
    if dim is None and hasattr(cls, "output_width"):
        dim = cls.output_width(**options)
    if dim is None:
        raise ValueError(f"backbone '{name}' needs --dim (the h_t width); only a checkpoint-backed backbone fixes its own")
    state = dataset.features.get("observation.state")
    state_dim = int(np.prod(state["shape"])) if state else 0
    if embodiment is None and dataset.robot_type in REGISTRY.names("embodiments"):
        embodiment = dataset.robot_type
    torch.manual_seed(seed)  # a backbone without weights is still the same one on a rerun
    backbone = cls(out_dim=dim, state_dim=state_dim, embodiment=resolve_embodiment(embodiment) if embodiment else None,
                   **dict(options))
    return backbone.eval().requires_grad_(False)


def backbone_stamp(name: str, backbone: torch.nn.Module, options: Mapping[str, Any]) -> dict[str, Any]:
    """{backbone, options, config_hash}: the hash covers the options, every parameter and buffer
    (bytes), and the content of any option that names a file."""
    digest = hashlib.sha256()
    # a path option counts by content (below / the parameters), not by how it was spelled
    spelled = {k: "<path>" if isinstance(v, (str, Path)) and Path(v).exists() else v for k, v in options.items()}
    digest.update(json.dumps({"backbone": name, "options": spelled, "class": type(backbone).__qualname__},
                             sort_keys=True, default=str).encode())
    for key, tensor in sorted(backbone.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{key}:{t.dtype}:{list(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    for value in options.values():
        if isinstance(value, (str, Path)) and Path(value).is_file():
            digest.update(hashlib.sha256(Path(value).read_bytes()).digest())
    return {"backbone": name, "options": json.loads(json.dumps(dict(options), default=str)),
            "config_hash": digest.hexdigest()}


def _inputs(dataset: LeRobotDataset, backbone) -> list[str]:
    """Stored columns the backbone reads: its cameras (all stored ones if it names none), state, env."""
    cameras = getattr(backbone, "cameras", None)
    images = [k for k, ft in dataset.features.items() if ft["dtype"] == "image"]
    if cameras is not None:
        wanted = [f"observation.images.{c}" for c in cameras]
        missing = [k for k in wanted if k not in dataset.features]
        if missing:
            raise DatasetError(f"{dataset.root}: backbone camera '{missing[0]}' is not in the dataset; "
                               f"its cameras: {', '.join(images) or '(none)'}")
        images = wanted
    return images + [k for k in NUMERIC_INPUTS if k in dataset.features]


def frame_batch(batch: pa.RecordBatch, dataset: LeRobotDataset, device) -> dict[str, Any]:
    """Stored rows -> the backbone's batch (frames [n, 3, h, w] in [0, 1], tasks, numeric [n, d])."""
    out: dict[str, Any] = {}
    for name in batch.schema.names:
        ft = dataset.features.get(name)
        if ft is None:
            continue
        if ft["dtype"] == "image":
            frames = np.stack([decode_image(cell, dataset.root) for cell in batch.column(name).to_pylist()])
            out[name] = torch.from_numpy(frames).permute(0, 3, 1, 2).float().div(255.0).to(device)
        else:
            values = column_to_numpy(batch.column(name), list(ft["shape"]), key=name)
            out[name] = torch.from_numpy(values.astype(np.float32)).reshape(batch.num_rows, -1).to(device)
    out["task"] = [dataset.tasks[int(i)] for i in batch.column("task_index").to_numpy()]
    return out


def compute_features(data: str | Path, backbone_name: str, options: Mapping[str, Any] | None = None, *,
                     dim: int | None = None, embodiment: str | None = None, batch_size: int = 8,
                     replace: bool = False, device: str = "cpu", seed: int = 0,
                     progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run ``backbone_name`` over the dataset at ``data`` and store its h_t (see the module doc).

    progress(done_frames, total_frames) after each batch.  -> summary {backbone, config_hash,
    tokens, width, files, skipped, frames}.
    """
    options = dict(options or {})
    dataset = LeRobotDataset(data, keys=[])
    backbone = build_backbone(backbone_name, dataset, options, dim, embodiment, seed).to(device)
    stamp = backbone_stamp(backbone_name, backbone, options)
    read = _inputs(dataset, backbone)
    shape: dict[str, list[int]] = {}

    @torch.no_grad()
    def run(rows: pa.RecordBatch) -> dict[str, np.ndarray]:
        h, mask = backbone(frame_batch(rows, dataset, device))  # [n, S, Dh], [n, S]
        if shape and list(h.shape[1:]) != shape["h"]:
            raise DatasetError(f"backbone '{backbone_name}' gave h_t {list(h.shape[1:])} here, {shape['h']} before: "
                               "cached features need a fixed token count")
        return {FEATURES_KEY: h.float().cpu().numpy().astype(np.float16), MASK_KEY: mask.bool().cpu().numpy()}

    # the token count S and width Dh come from one batch of the first frames
    first = next(_first_rows(dataset, read, min(batch_size, max(dataset.num_frames, 1))), None)
    if first is None:
        raise DatasetError(f"{dataset.root} has no frames to compute features for")
    probe = run(first)[FEATURES_KEY]
    shape["h"] = list(probe.shape[1:])
    S, D = shape["h"]
    features = {FEATURES_KEY: {"dtype": "float16", "shape": [S, D], "names": None},
                MASK_KEY: {"dtype": "bool", "shape": [S], "names": None}}
    seen = [0]

    def advance(n: int) -> None:
        seen[0] += n
        if progress:
            progress(seen[0], dataset.num_frames)

    done = add_frame_columns(dataset.root, features, stamp, run, read, batch_size=batch_size, replace=replace,
                             advance=advance)
    return {"backbone": backbone_name, "config_hash": stamp["config_hash"], "tokens": S, "width": D, **done}


def _first_rows(dataset: LeRobotDataset, read: list[str], n: int):
    import pyarrow.parquet as pq

    from moss_core.data.columns import data_files

    for path in data_files(dataset):
        yield from pq.ParquetFile(path).iter_batches(batch_size=n, columns=read + ["task_index"])
        return
