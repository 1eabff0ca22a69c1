"""Derived per-frame columns added to a committed LeRobot dataset (e.g. cached VLM features).

``add_frame_columns`` streams every data file the committed episodes reference, batch by
batch, computes the new columns for each batch and writes the file again with the new
columns beside the old ones (a temp file, renamed over the original: ``moss_core.io``).  The
old columns are copied unchanged, so a reader that trusts info.json sees the same dataset
before and after each rename.  The commit point is the dataset's own: info.json, written
last, declares the new features and the stamp of what computed them
(``info["moss_derived"][key] = stamp``).

Resumable: each rewritten file carries the stamp in its parquet metadata, so a run that was
killed skips the files it had finished.  Refusal: features already committed under another
stamp (another backbone, another config) are not overwritten unless ``replace=True``.
Memory: one batch of frames at a time (the new columns are never all in memory).
One writer at a time: the whole run holds the dataset writer's advisory lock
(``fcntl.flock`` on ``root/.moss-writer.lock``), so no episodes are appended meanwhile.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from moss_core.data.cells import DatasetError, arrow_type, fixed_list_array
from moss_core.data.lerobot import DATA_PATH, LeRobotDataset, WriterLock, normalise_features
from moss_core.io import atomic_path, atomic_write_json

STAMPS = "moss_derived"  # info.json: {feature key: stamp}
FILE_STAMP = b"moss_derived"  # parquet schema metadata: json {feature key: stamp}

#: batch of stored rows (pyarrow) -> {new feature key: array [n, *shape]}
Compute = Callable[[pa.RecordBatch], Mapping[str, np.ndarray]]


def committed_stamp(root: str | Path, key: str) -> dict[str, Any] | None:
    """The stamp under which feature ``key`` was committed (None: not a derived feature)."""
    info = json.loads((Path(root) / "meta/info.json").read_text())
    return info.get(STAMPS, {}).get(key)


def data_files(ds: LeRobotDataset) -> list[Path]:
    """The data files the committed episodes reference, in order."""
    template = ds.info.get("data_path", DATA_PATH)
    pairs = sorted({(int(e.get("data/chunk_index", 0)), int(e.get("data/file_index", 0))) for e in ds.episodes})
    return [ds.root / template.format(chunk_index=c, file_index=f, episode_chunk=c, episode_index=f) for c, f in pairs]


def _file_stamps(path: Path) -> dict[str, Any]:
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[FILE_STAMP]) if FILE_STAMP in meta else {}


def add_frame_columns(root: str | Path, features: Mapping[str, Mapping[str, Any]], stamp: Mapping[str, Any],
                      compute: Compute, read: Iterable[str], *, batch_size: int = 8, replace: bool = False,
                      advance: Callable[[int], None] | None = None) -> dict[str, int]:
    """Add ``features`` ({key: {dtype, shape, names}}) to every frame of the dataset at ``root``.

    read: the stored columns ``compute`` needs (besides index, episode_index, frame_index,
    task_index, which are always read).  advance(n) is called after each n frames (progress).
    -> {"files": rewritten, "skipped": already done, "frames": computed}.
    """
    root = Path(root)
    feats = normalise_features(features)
    LeRobotDataset(root, keys=[])  # a dataset at all, before a lock file is made in the folder
    with writer_lock(root):
        return _add_locked(root, feats, stamp, compute, read, batch_size, replace, advance)


@contextlib.contextmanager
def writer_lock(root: Path):
    """Hold the dataset writer's own advisory lock (``LeRobotWriter``'s) for the block, or refuse."""
    lock = WriterLock(root)
    try:
        yield
    finally:
        lock.release()


def _add_locked(root: Path, feats: dict[str, dict[str, Any]], stamp: Mapping[str, Any], compute: Compute,
                read: Iterable[str], batch_size: int, replace: bool,
                advance: Callable[[int], None] | None) -> dict[str, int]:
    ds = LeRobotDataset(root, keys=[])  # the committed episodes; no feature is loaded
    stamp = dict(stamp)
    for key in feats:
        old = ds.info.get(STAMPS, {}).get(key)
        if key in ds.features and old is None:
            raise DatasetError(f"{root}: feature '{key}' is recorded data, not derived features; it is never replaced")
        if old is not None and old != stamp and not replace:
            raise DatasetError(
                f"{root}: '{key}' holds features of {_describe(old)}, not {_describe(stamp)}; "
                "pass replace to overwrite them")
        if old == stamp and all(k in ds.features for k in feats):
            if advance:
                advance(ds.num_frames)
            return {"files": 0, "skipped": len(data_files(ds)), "frames": 0}
    columns = sorted(set(read) | {"index", "episode_index", "frame_index", "task_index"})
    done = {"files": 0, "skipped": 0, "frames": 0}
    for path in data_files(ds):
        if all(_file_stamps(path).get(k) == stamp for k in feats):
            done["skipped"] += 1
            if advance:
                advance(pq.ParquetFile(path).metadata.num_rows)
            continue
        _rewrite(path, feats, stamp, compute, columns, batch_size, advance)
        done["files"] += 1
        done["frames"] += pq.ParquetFile(path).metadata.num_rows
    _commit(root, ds.info, feats, stamp)
    return done


def _rewrite(path: Path, feats: dict[str, dict[str, Any]], stamp: dict[str, Any], compute: Compute,
             columns: list[str], batch_size: int, advance: Callable[[int], None] | None) -> None:
    source = pq.ParquetFile(path)
    kept = [f for f in source.schema_arrow if f.name not in feats]  # a stale attempt's columns are dropped
    missing = [c for c in columns if c not in source.schema_arrow.names]
    if missing:
        raise DatasetError(f"{path}: column '{missing[0]}' is not stored in this data file")
    stamps = {k: v for k, v in _file_stamps(path).items() if k not in feats} | {k: stamp for k in feats}
    metadata = dict(source.schema_arrow.metadata or {}) | {FILE_STAMP: json.dumps(stamps).encode()}
    schema = pa.schema(kept + [pa.field(k, arrow_type(ft)) for k, ft in feats.items()], metadata=metadata)
    with atomic_path(path) as tmp:
        writer = pq.ParquetWriter(tmp, schema)
        try:
            for batch in source.iter_batches(batch_size=batch_size):
                new = compute(batch.select(columns))
                arrays = [batch.column(f.name) for f in kept]
                for k, ft in feats.items():
                    if k not in new:
                        raise DatasetError(f"derived feature computation returned no '{k}' (returned: {sorted(new)})")
                    arrays.append(_column(k, ft, np.asarray(new[k]), batch.num_rows))
                writer.write_batch(pa.RecordBatch.from_arrays(arrays, schema=schema))
                if advance:
                    advance(batch.num_rows)
        finally:
            writer.close()


def _column(key: str, ft: Mapping[str, Any], values: np.ndarray, n: int) -> pa.Array:
    shape = list(ft["shape"])
    if values.shape[0] != n or list(values.shape[1:]) != shape and not (shape == [1] and values.ndim == 1):
        raise DatasetError(f"derived feature '{key}': got {list(values.shape)} for {n} frames, declared {shape}")
    values = values.astype(np.dtype(ft["dtype"]), copy=False)
    if np.issubdtype(values.dtype, np.floating) and not np.isfinite(values).all():
        raise DatasetError(f"derived feature '{key}' has non-finite values as {ft['dtype']} (overflow?)")
    return fixed_list_array(values, shape)


def _commit(root: Path, info_then: dict[str, Any], feats: dict[str, dict[str, Any]], stamp: dict[str, Any]) -> None:
    """info.json last: the new features and their stamp become part of the dataset."""
    info = json.loads((root / "meta/info.json").read_text())
    if (info["total_episodes"], info["total_frames"]) != (info_then["total_episodes"], info_then["total_frames"]):
        raise DatasetError(f"{root}: episodes were added while features were computed; run again to cover them")
    info["features"] = {**info["features"], **feats}
    info[STAMPS] = {**info.get(STAMPS, {}), **{k: stamp for k in feats}}
    atomic_write_json(root / "meta/info.json", info)


def _describe(stamp: Mapping[str, Any]) -> str:
    return f"backbone '{stamp.get('backbone', '?')}' (config {str(stamp.get('config_hash', '?'))[:12]})"
