"""LeRobot v3.0 datasets, read and written with pyarrow alone (no `lerobot`, no `datasets`).

Layout (what LeRobot's ``CODEBASE_VERSION = "v3.0"`` writes, many episodes per file)::

    root/
      meta/info.json                              schema: features {key: dtype, shape, names},
                                                  fps, robot_type, totals, path templates
      meta/stats.json                             {key: {mean, std, min, max, count}}
      meta/tasks.parquet                          one row per task string -> task_index
      meta/episodes/chunk-000/file-000.parquet    one row per episode: episode_index, tasks,
                                                  length, dataset_from_index/to_index,
                                                  data/chunk_index, data/file_index,
                                                  extra meta columns (success, hidden, ...)
      data/chunk-000/file-000.parquet             one row per frame: index, episode_index,
                                                  frame_index, timestamp, task_index and one
                                                  column per feature

Features of shape ``[1]`` are plain scalar columns, vectors are fixed-size lists, ``image``
features are ``struct<bytes: binary, path: string>`` holding PNG bytes (the Hugging Face
``Image`` encoding), so a dataset recorded by LeRobot with images in the parquet loads as is.
``video`` features need a video decoder and are refused with a clear message when requested.

Writing is safe against kills and against a second writer:

* one writer at a time: ``create`` takes an advisory lock (``fcntl.flock`` on
  ``.moss-writer.lock`` in the dataset folder) for the writer's life; a second writer is
  refused with a clear message, and the lock dies with its process;
* every file is written under a unique temp name and renamed (``moss_core.io``); a session
  only ever adds new data/episode files, never rewrites a committed one;
* commit order: data file, episodes file, tasks, stats, and last ``meta/info.json``, which
  also records the sha256 of the stats it commits.  That last rename makes the episodes
  visible.  A reader trusts only the episodes info.json counts and the files they
  reference; stats.json that is ahead of info.json (a kill between the two renames) is
  recognised by its digest and replaced by the committed episodes' own statistics;
* the next writer, holding the lock, removes what a killed writer left (temp files,
  episode and data files no committed episode references) before it adds anything.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from moss_core.data.cells import (
    DatasetError,
    arrow_type,
    column_to_numpy,
    decode_image,
    encode_png,
    fixed_list_array,
)
from moss_core.io import atomic_path, atomic_write_bytes

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder, as LeRobot
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"

# Columns every frame carries (LeRobot's DEFAULT_FEATURES).
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")
VISUAL_DTYPES = ("image", "video")
LOCK_FILE = ".moss-writer.lock"
STATS_DIGEST = "moss_stats_sha256"  # info.json key: digest of the meta/stats.json it commits


class StatsIgnoredWarning(UserWarning):
    """meta/stats.json is not the one meta/info.json committed, so it is ignored and rebuilt."""


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2) + "\n").encode()


def _atomic_write_table(path: Path, table: pa.Table) -> None:
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_parquet(path: Path, root: Path | None = None, **kwargs: Any) -> pa.Table:
    """pq.read_table with a DatasetError naming the file for a corrupt or unreadable one."""
    try:
        return pq.read_table(path, **kwargs)
    except (pa.ArrowException, OSError) as exc:
        name = path.relative_to(root) if root is not None else path
        raise DatasetError(f"{root or path.parent}: {name} is corrupt or unreadable ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


class WriterLock:
    """Advisory exclusive lock on ``root/.moss-writer.lock`` (held until ``release`` or process exit)."""

    def __init__(self, root: Path):
        root.mkdir(parents=True, exist_ok=True)
        self.path = root / LOCK_FILE
        self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.release()
            raise DatasetError(f"{root} is being written by another process (it holds {LOCK_FILE}); wait for it "
                               "to finish, then append, or write to another folder") from None
        except OSError:
            self.release()
            raise

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _stats_shape(ft: Mapping[str, Any]) -> list[int]:
    return [int(ft["shape"][2]), 1, 1] if ft["dtype"] == "image" else list(ft["shape"])


def committed_episode_stats(rows: list[dict[str, Any]], features: Mapping[str, Mapping[str, Any]]
                            ) -> dict[str, dict[str, Any]] | None:
    """Dataset stats merged from committed episode rows' ``stats/<key>/*`` columns (None if a row lacks them)."""
    merged: dict[str, RunningStats] = {}
    for k, ft in features.items():
        if ft["dtype"] in ("bool", "video"):
            continue
        cols = [f"stats/{k}/{n}" for n in ("mean", "std", "min", "max", "count")]
        for r in rows:
            if any(r.get(c) is None for c in cols):
                return None
            s = RunningStats.from_json({n: r[c] for n, c in zip(("mean", "std", "min", "max", "count"), cols)})
            merged[k] = merged[k].merge(s) if k in merged else s
    out = {}
    for k, s in merged.items():
        d = s.to_json()
        shape = _stats_shape(features[k])
        out[k] = {n: (np.asarray(v).reshape(shape).tolist() if n != "count" else v) for n, v in d.items()}
    return out


def _episode_rows(root: Path) -> list[tuple[Path, list[dict[str, Any]]]]:
    """[(episodes file, its rows)] for every meta/episodes file (one vanishing mid-listing is skipped)."""
    out = []
    for p in sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet")):
        try:
            rows = read_parquet(p, root).to_pylist()
        except DatasetError:
            if not p.exists():
                continue
            raise
        out.append((p, rows))
    return out


def normalise_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Check dtype/shape of every user feature; returns {key: {dtype, shape(list), names}}."""
    out: dict[str, dict[str, Any]] = {}
    for key, ft in features.items():
        if key in DEFAULT_FEATURES:
            continue  # the writer fills those itself
        if "dtype" not in ft or "shape" not in ft:
            raise DatasetError(f"feature '{key}' needs 'dtype' and 'shape', got keys {sorted(ft)}")
        dtype = ft["dtype"]
        if dtype not in NUMERIC_DTYPES + VISUAL_DTYPES:
            raise DatasetError(
                f"feature '{key}': dtype '{dtype}' not in {', '.join(NUMERIC_DTYPES + VISUAL_DTYPES)}"
            )
        shape = [int(s) for s in ft["shape"]]
        if not shape or any(s <= 0 for s in shape):
            raise DatasetError(f"feature '{key}': shape {shape} must be a non-empty list of positive ints")
        if dtype == "video":
            raise DatasetError(f"feature '{key}': the writer stores cameras as 'image' features, not 'video'")
        if dtype == "image" and (len(shape) != 3 or shape[2] not in (1, 3, 4)):
            raise DatasetError(f"feature '{key}': image shape must be [height, width, channels], got {shape}")
        out[key] = {"dtype": dtype, "shape": shape, "names": ft.get("names")}
    return out


# ---------------------------------------------------------------------------------------------
# running statistics (mean/std/min/max/count), mergeable across episodes and appends
# ---------------------------------------------------------------------------------------------
@dataclass
class RunningStats:
    """Per-channel moments of a feature: sums in float64 so millions of frames stay exact."""

    count: int
    total: np.ndarray
    total_sq: np.ndarray
    minimum: np.ndarray
    maximum: np.ndarray

    @classmethod
    def of(cls, x: np.ndarray) -> "RunningStats":
        """x [N, *C] -> stats over axis 0, shape C."""
        x = x.astype(np.float64)
        return cls(x.shape[0], x.sum(0), np.square(x).sum(0), x.min(0), x.max(0))

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "RunningStats":
        count = int(np.asarray(d["count"]).reshape(-1)[0])
        mean, std = np.asarray(d["mean"], np.float64), np.asarray(d["std"], np.float64)
        return cls(count, mean * count, (np.square(std) + np.square(mean)) * count,
                   np.asarray(d["min"], np.float64), np.asarray(d["max"], np.float64))

    def merge(self, other: "RunningStats") -> "RunningStats":
        return RunningStats(self.count + other.count, self.total + other.total, self.total_sq + other.total_sq,
                            np.minimum(self.minimum, other.minimum), np.maximum(self.maximum, other.maximum))

    def to_json(self) -> dict[str, Any]:
        mean = self.total / max(self.count, 1)
        with np.errstate(invalid="ignore"):  # inf in a column (written with check_finite=False)
            var = np.maximum(self.total_sq / max(self.count, 1) - np.square(mean), 0.0)
        return {"mean": mean.tolist(), "std": np.sqrt(var).tolist(), "min": self.minimum.tolist(),
                "max": self.maximum.tolist(), "count": [self.count]}


def _stats_of(ft: Mapping[str, Any], values: np.ndarray) -> RunningStats:
    if ft["dtype"] == "image":
        x = values.astype(np.float64) / 255.0  # [N, h, w, c]
        c = x.shape[-1]
        flat = x.reshape(-1, c)
        s = RunningStats.of(flat)
        # the moments are over pixels; count frames as LeRobot does, keep shape [c, 1, 1]
        scale = values.shape[0] / flat.shape[0]
        return RunningStats(values.shape[0], (s.total * scale).reshape(c, 1, 1),
                            (s.total_sq * scale).reshape(c, 1, 1), s.minimum.reshape(c, 1, 1),
                            s.maximum.reshape(c, 1, 1))
    return RunningStats.of(values.reshape(values.shape[0], *ft["shape"]))


# ---------------------------------------------------------------------------------------------
# writer
# ---------------------------------------------------------------------------------------------
class LeRobotWriter:
    """Writes episodes frame by frame into a LeRobot v3.0 dataset.

    Frames of the current episode are buffered; ``save_episode`` streams them into this
    session's data file (a temp file until ``close``).  ``close`` renames the data file into
    place, writes the episodes file, tasks, stats and finally info.json (the commit point).
    """

    def __init__(self, root: Path, info: dict[str, Any], check_finite: bool, lock: WriterLock | None = None,
                 committed: list[dict[str, Any]] | None = None):
        self.root = root
        self.info = info
        self._lock = lock
        self.features = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
        self.fps = float(info["fps"])
        self.check_finite = check_finite
        self._episode_base = int(info["total_episodes"])
        self._frame_base = int(info["total_frames"])
        self._tasks: dict[str, int] = {}
        self._stats: dict[str, RunningStats] = {}
        if (root / "meta/tasks.parquet").exists():
            t = read_parquet(root / "meta/tasks.parquet", root).to_pydict()
            self._tasks = dict(zip(t["task"], (int(i) for i in t["task_index"])))
        stats = _committed_stats(root, info, committed or [], self.features, appending=True)
        self._stats = {k: RunningStats.from_json(v) for k, v in stats.items() if k in self.features}
        self._file_index = self._next_file_index()
        self._data_path = root / DATA_PATH.format(chunk_index=self._file_index // CHUNKS_SIZE,
                                                  file_index=self._file_index % CHUNKS_SIZE)
        self._data_commit: contextlib.AbstractContextManager[Path] | None = None  # atomic_path of the data file
        self._schema = pa.schema(
            [(k, arrow_type(ft)) for k, ft in self.features.items()]
            + [("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
               ("index", pa.int64()), ("task_index", pa.int64())]
        )
        self._pq: pq.ParquetWriter | None = None
        self._frames: list[dict[str, np.ndarray]] = []
        self._frame_tasks: list[str] = []
        self._episodes: list[dict[str, Any]] = []
        self._n_written = 0
        self._closed = False

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | Path, fps: float, robot_type: str,
               features: Mapping[str, Mapping[str, Any]], append: bool = False,
               check_finite: bool = True) -> "LeRobotWriter":
        """Open ``root`` for writing.  An existing dataset needs ``append=True`` and the same schema."""
        root = Path(root)
        feats = normalise_features(features)
        lock = WriterLock(root)  # before reading anything: the committed state cannot move under us
        try:
            return cls._open_locked(root, fps, robot_type, feats, append, check_finite, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _open_locked(cls, root: Path, fps: float, robot_type: str, feats: dict[str, dict[str, Any]], append: bool,
                     check_finite: bool, lock: WriterLock) -> "LeRobotWriter":
        info_path = root / "meta/info.json"
        committed: list[dict[str, Any]] = []
        if info_path.exists():
            if not append:
                raise DatasetError(f"{root} already holds a dataset (meta/info.json); pass append=True (--append) to add episodes")
            info = _read_info(root)
            old = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
            if set(old) != set(feats):
                raise DatasetError(
                    f"cannot append to {root}: feature keys differ; missing here: {sorted(set(old) - set(feats))}, "
                    f"new here: {sorted(set(feats) - set(old))}"
                )
            for k, ft in feats.items():
                if old[k]["dtype"] != ft["dtype"] or list(old[k]["shape"]) != ft["shape"]:
                    raise DatasetError(
                        f"cannot append to {root}: feature '{k}' is {old[k]['dtype']} {list(old[k]['shape'])} "
                        f"there, {ft['dtype']} {ft['shape']} here"
                    )
            if not math.isclose(float(info["fps"]), float(fps)):
                raise DatasetError(f"cannot append to {root}: fps {info['fps']} there, {fps} here")
            if info.get("robot_type") != robot_type:
                raise DatasetError(f"cannot append to {root}: robot_type '{info.get('robot_type')}' there, '{robot_type}' here")
            committed = _remove_uncommitted(root, info)
        else:
            _remove_uncommitted(root, None)
            info = {
                "codebase_version": CODEBASE_VERSION,
                "robot_type": robot_type,
                "total_episodes": 0,
                "total_frames": 0,
                "total_tasks": 0,
                "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 500,
                "fps": fps,
                "splits": {},
                "data_path": DATA_PATH,
                "video_path": None,
                "features": {**feats, **DEFAULT_FEATURES},
            }
        return cls(root, info, check_finite, lock, committed)

    def _next_file_index(self) -> int:
        used = [-1]
        for p in self.root.glob("data/chunk-*/file-*.parquet"):
            m = re.match(r"chunk-(\d+)/file-(\d+)\.parquet$", f"{p.parent.name}/{p.name}")
            if m:
                used.append(int(m.group(1)) * CHUNKS_SIZE + int(m.group(2)))
        return max(used) + 1

    # -- writing -------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return self._episode_base + len(self._episodes)

    def add_frame(self, frame: Mapping[str, Any], task: str) -> None:
        """One time step: {feature key: array of the declared shape}, plus its task string."""
        if self._closed:
            raise DatasetError("add_frame after close()")
        missing = sorted(set(self.features) - set(frame))
        extra = sorted(set(frame) - set(self.features) - {"task"})
        if missing or extra:
            raise DatasetError(
                f"frame {len(self._frames)} of episode {self.num_episodes}: missing keys {missing}, unknown keys "
                f"{extra}; declared features: {sorted(self.features)}"
            )
        row: dict[str, np.ndarray] = {}
        for k, ft in self.features.items():
            v = np.asarray(frame[k])
            dtype = np.uint8 if ft["dtype"] == "image" else np.dtype(ft["dtype"])
            if list(v.shape) != ft["shape"] and not (ft["shape"] == [1] and v.shape == ()):
                raise DatasetError(
                    f"feature '{k}' in frame {len(self._frames)} of episode {self.num_episodes}: shape "
                    f"{list(v.shape)}, declared {ft['shape']}"
                )
            v = v.astype(dtype, copy=False).reshape(ft["shape"])
            if self.check_finite and np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
                raise DatasetError(
                    f"non-finite value (NaN/inf) in '{k}', episode {self.num_episodes}, frame {len(self._frames)}"
                )
            row[k] = v
        self._frames.append(row)
        self._frame_tasks.append(str(task))

    def save_episode(self, meta: Mapping[str, Any] | None = None) -> int:
        """Flush the buffered frames as one episode; ``meta`` adds per-episode columns. -> episode_index."""
        if not self._frames:
            raise DatasetError(f"save_episode with no frames (episode {self.num_episodes})")
        ep = self.num_episodes
        n = len(self._frames)
        start = self._frame_base + self._n_written
        for task in self._frame_tasks:
            if task not in self._tasks:
                self._tasks[task] = len(self._tasks)
        columns: dict[str, pa.Array] = {}
        ep_stats: dict[str, RunningStats] = {}
        for k, ft in self.features.items():
            values = np.stack([f[k] for f in self._frames])  # [n, *shape]
            if ft["dtype"] == "image":
                columns[k] = pa.array([{"bytes": encode_png(img), "path": None} for img in values],
                                      type=arrow_type(ft))
            else:
                columns[k] = fixed_list_array(values, ft["shape"])
            if ft["dtype"] != "bool":
                ep_stats[k] = _stats_of(ft, values)
        frame_index = np.arange(n, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(n, ep, dtype=np.int64))
        columns["index"] = pa.array(start + frame_index)
        columns["task_index"] = pa.array(np.array([self._tasks[t] for t in self._frame_tasks], dtype=np.int64))
        table = pa.Table.from_pydict(columns, schema=self._schema)
        try:
            if self._pq is None:
                self._data_commit = atomic_path(self._data_path)
                self._pq = pq.ParquetWriter(self._data_commit.__enter__(), self._schema)
            self._pq.write_table(table)
        except (pa.ArrowException, OSError) as exc:
            raise _write_error(self._data_path, exc) from None
        for k, s in ep_stats.items():
            self._stats[k] = self._stats[k].merge(s) if k in self._stats else s
        record: dict[str, Any] = {
            "episode_index": ep,
            "tasks": list(dict.fromkeys(self._frame_tasks)),
            "length": n,
            "data/chunk_index": self._file_index // CHUNKS_SIZE,
            "data/file_index": self._file_index % CHUNKS_SIZE,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
        }
        for k, s in ep_stats.items():
            for name, val in s.to_json().items():
                record[f"stats/{k}/{name}"] = np.asarray(val, dtype=np.float64).reshape(-1).tolist()
        for k, v in (meta or {}).items():
            if k in record:
                raise DatasetError(f"episode meta key '{k}' clashes with a reserved episode column")
            record[k] = json.dumps(v) if isinstance(v, (dict, list, tuple)) else v
        self._episodes.append(record)
        self._n_written += n
        self._frames, self._frame_tasks = [], []
        return ep

    def close(self) -> Path:
        """Commit: data file, episodes file, tasks, stats, then info.json (the one rename that makes
        this session's episodes visible).  Unsaved frames are dropped."""
        if self._closed:
            return self.root
        self._closed = True
        try:
            if self._pq is None:  # nothing written this session
                if not (self.root / "meta/info.json").exists():
                    atomic_write_bytes(self.root / "meta/info.json", _json_bytes(self.info))
                return self.root
            try:
                self._pq.close()
            except (pa.ArrowException, OSError) as exc:
                raise _write_error(self._data_path, exc) from None
            commit, self._data_commit = self._data_commit, None
            commit.__exit__(None, None, None)  # fsync + rename: the data file is in place, not yet referenced
            ep_path = self.root / EPISODES_PATH.format(chunk_index=self._file_index // CHUNKS_SIZE,
                                                       file_index=self._file_index % CHUNKS_SIZE)
            _atomic_write_table(ep_path, _episodes_table(self._episodes))
            tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
            _atomic_write_table(self.root / "meta/tasks.parquet",
                                pa.table({"task_index": pa.array([i for _, i in tasks], pa.int64()),
                                          "task": pa.array([t for t, _ in tasks], pa.string())}))
            info = dict(self.info)
            info["total_episodes"] = self.num_episodes
            info["total_frames"] = self._frame_base + self._n_written
            info["total_tasks"] = len(self._tasks)
            info["splits"] = {"train": f"0:{self.num_episodes}"}
            _write_stats_then_info(self.root, {k: s.to_json() for k, s in self._stats.items()}, info)
            return self.root
        finally:
            self._drop_data_temp()
            self.release()

    def _drop_data_temp(self) -> None:
        if self._data_commit is not None:  # the session's data file never made it: remove its temp
            commit, self._data_commit = self._data_commit, None
            with contextlib.suppress(Exception):
                commit.__exit__(DatasetError, DatasetError("write abandoned"), None)

    def release(self) -> None:
        """Give up the writer lock (close() and an error exit do it; a killed process loses it anyway)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "LeRobotWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        if self._pq is not None:  # an error: leave the committed dataset as it was
            with contextlib.suppress(Exception):
                self._pq.close()
        self._drop_data_temp()
        self._closed = True
        self.release()


def _write_error(path: Path, exc: BaseException) -> BaseException:
    """An OSError that names its file stays as it is (the CLI prints FILE: reason); else a DatasetError naming ``path``."""
    if isinstance(exc, OSError) and exc.filename:
        return exc
    return DatasetError(f"cannot write {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")


def _read_info(root: Path) -> dict[str, Any]:
    path = root / "meta/info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{root}: meta/info.json is unreadable ({type(exc).__name__}: {exc})") from None
    for key in ("features", "fps", "total_episodes", "total_frames"):
        if key not in info:
            raise DatasetError(f"{root}: meta/info.json has no '{key}'")
    return info


def _stats_digest_ok(root: Path, info: Mapping[str, Any]) -> bool:
    """stats.json is the one info.json committed (always true for a dataset written elsewhere)."""
    want = info.get(STATS_DIGEST)
    path = root / "meta/stats.json"
    if want is None:
        return True
    return path.exists() and hashlib.sha256(path.read_bytes()).hexdigest() == want


def _write_stats_then_info(root: Path, stats: Mapping[str, Any], info: Mapping[str, Any]) -> None:
    """meta/stats.json, then meta/info.json committing it by its sha256: the one rename that makes
    both visible.  A kill between the two leaves a stats.json that info.json does not commit."""
    data = _json_bytes(dict(stats))
    atomic_write_bytes(root / "meta/stats.json", data)
    atomic_write_bytes(root / "meta/info.json", _json_bytes({**info, STATS_DIGEST: hashlib.sha256(data).hexdigest()}))


def commit_stats(root: str | os.PathLike, stats: Mapping[str, Any]) -> Path:
    """Replace a dataset's meta/stats.json by ``stats`` ({key: {mean, std, min, max, count}}) and
    commit it, as the writer does: under the writer lock, stats.json first, then info.json with its
    sha256.  The way to use hand-set statistics (a stats.json edited in place is ignored)."""
    root = Path(root)
    _read_info(root)  # not a dataset: refused before the lock file is made
    lock = WriterLock(root)
    try:
        _write_stats_then_info(root, stats, _read_info(root))
    finally:
        lock.release()
    return root / "meta/stats.json"


def _committed_stats(root: Path, info: Mapping[str, Any], rows: list[dict[str, Any]],
                     features: Mapping[str, Mapping[str, Any]], appending: bool = False) -> dict[str, dict[str, Any]]:
    """meta/stats.json if info.json committed it, else the committed episodes' stats merged, with
    a StatsIgnoredWarning naming the file (``appending``: the writer's, which will overwrite it)."""
    path = root / "meta/stats.json"
    if _stats_digest_ok(root, info):
        if not path.exists():
            return {}
        try:
            return json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{root}: meta/stats.json is unreadable ({exc})") from None
    stats = committed_episode_stats(rows, features)
    if stats is None:
        raise DatasetError(f"{root}: meta/stats.json is not the one meta/info.json committed, and the episodes "
                           "carry no stats to rebuild it from")
    # after a kill between the two renames this is right; after an edit by hand it would hide the edit
    warnings.warn(f"{path} is not the one meta/info.json committed by its sha256: a write stopped "
                  "between the two, or the file was edited. It is ignored and the stats are rebuilt from the "
                  f"committed episodes{'; appending will overwrite it' if appending else ''}. To use an edited "
                  f"stats.json, commit it with moss_core.data.lerobot.commit_stats (it writes its sha256 into "
                  f"info.json's '{STATS_DIGEST}').", StatsIgnoredWarning, stacklevel=3)
    return stats


def _remove_uncommitted(root: Path, info: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """With the writer lock held: delete what a killed writer left; -> the committed episode rows.

    Left-overs: temp files, episode files holding no committed episode, data files that no
    committed episode references.
    """
    n = int(info["total_episodes"]) if info is not None else 0
    for folder in (root / "data", root / "meta"):
        for tmp in folder.rglob(".*.tmp") if folder.exists() else []:
            if tmp.is_file():
                tmp.unlink(missing_ok=True)
    committed: list[dict[str, Any]] = []
    for path, rows in _episode_rows(root):
        keep = [r for r in rows if int(r["episode_index"]) < n]
        if keep:
            committed.extend(keep)
        else:
            path.unlink()
    used = {(int(r.get("data/chunk_index", 0)), int(r.get("data/file_index", 0))) for r in committed}
    template = (info or {}).get("data_path", DATA_PATH)
    keep_files = {root / template.format(chunk_index=c, file_index=f) for c, f in used}
    for p in root.glob("data/chunk-*/file-*.parquet"):
        if p not in keep_files:
            p.unlink()
    return committed


def _episodes_table(records: list[dict[str, Any]]) -> pa.Table:
    keys: list[str] = []
    for r in records:
        keys.extend(k for k in r if k not in keys)
    return pa.table({k: pa.array([r.get(k) for r in records]) for k in keys})


# ---------------------------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------------------------
def _short(xs: list[int], n: int = 8) -> str:
    return ", ".join(map(str, xs[:n])) + (", ..." if len(xs) > n else "")


def _check_episode_bounds(root: Path, episodes: list[dict[str, Any]], index: np.ndarray, episode_index: np.ndarray,
                          frame_index: np.ndarray) -> None:
    """Frames are rows 0..N-1 (by ``index``) and each episode's [from, to) holds exactly its own frames, in order."""
    n = len(index)
    if not np.array_equal(index, np.arange(n)):
        bad = int(np.flatnonzero(index != np.arange(n))[0])
        raise DatasetError(f"{root}: frame 'index' column is not 0..{n - 1} (row {bad} holds {int(index[bad])}; "
                           "duplicated or missing frames)")
    lo = 0
    for e in episodes:
        ep, a, b = int(e["episode_index"]), int(e["dataset_from_index"]), int(e["dataset_to_index"])
        length = int(e.get("length", b - a))
        if a != lo or b - a != length or b > n:
            raise DatasetError(f"{root}: meta/episodes gives episode {ep} rows [{a}, {b}) (length {length}); expected "
                               f"to start at row {lo} and span its length within the {n} frames")
        if not (episode_index[a:b] == ep).all() or not np.array_equal(frame_index[a:b], np.arange(b - a)):
            row = a + int(np.flatnonzero((episode_index[a:b] != ep) | (frame_index[a:b] != np.arange(b - a)))[0])
            raise DatasetError(f"{root}: meta/episodes puts row {row} in episode {ep}, but that frame says episode "
                               f"{int(episode_index[row])}, frame {int(frame_index[row])} (boundaries disagree with "
                               "episode_index)")
        lo = b
    if lo != n:
        raise DatasetError(f"{root}: meta/episodes covers rows [0, {lo}), the data holds {n} frames")
class LeRobotDataset:
    """A LeRobot v3.0 dataset in memory: numeric features as numpy, images decoded on demand.

    ``keys`` limits what is loaded (default: every feature); ``mapped`` names keys (among them)
    that are memory-mapped instead of loaded (``moss_core.data.mapped``: large per-frame
    columns such as cached VLM features or camera frames; never read into memory whole).  Attributes:
        features  {key: {dtype, shape, names}} from info.json (default columns excluded)
        arrays    {key: np.ndarray [N, *shape]} numeric features of all frames (not the mapped ones)
        mapped    {key: MappedColumn | MappedImages}: ``frames(key, rows)`` / ``image(key, i)`` read them
        episode_index, frame_index, task_index  [N] int64
        episodes  list of per-episode dicts (episode_index, length, from/to, tasks, meta columns)
        tasks     list[str] by task_index;  stats {key: {mean, std, min, max, count}}
    """

    def __init__(self, root: str | Path, keys: list[str] | None = None, mapped: list[str] | tuple[str, ...] = ()):
        self.root = Path(root)
        info_path = self.root / "meta/info.json"
        if not info_path.exists():
            raise DatasetError(f"{self.root} is not a LeRobot dataset: meta/info.json is missing")
        self.info = _read_info(self.root)
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DatasetError(f"{self.root}: codebase_version '{version}' is not supported; need v3.x (LeRobot v3.0 layout)")
        self.fps = float(self.info["fps"])
        self.robot_type = self.info.get("robot_type")
        self.features = {k: v for k, v in self.info["features"].items() if k not in DEFAULT_FEATURES}
        if keys is not None:
            unknown = [k for k in keys if k not in self.features]
            if unknown:
                raise DatasetError(
                    f"{self.root}: dataset has no feature {unknown[0]!r}; its features: {', '.join(sorted(self.features))}"
                )
            load = list(keys)
        else:
            load = list(self.features)
        outside = [k for k in mapped if k not in load]
        if outside:
            raise DatasetError(f"{self.root}: mapped feature {outside[0]!r} is not among the loaded keys")
        for k in load:
            if self.features[k]["dtype"] == "video":
                raise DatasetError(
                    f"feature '{k}' is stored as video (mp4); moss reads 'image' features from the parquet only"
                )
        # episodes: only those counted by info.json (the commit point)
        n_episodes = int(self.info["total_episodes"])
        ep_files = _episode_rows(self.root)
        if not ep_files and n_episodes:
            raise DatasetError(f"{self.root}: meta/episodes/chunk-*/file-*.parquet missing")
        ep_rows = sorted((r for _, rows in ep_files for r in rows if int(r["episode_index"]) < n_episodes),
                         key=lambda r: r["episode_index"])
        if [int(r["episode_index"]) for r in ep_rows] != list(range(n_episodes)):
            seen = [int(r["episode_index"]) for r in ep_rows]
            raise DatasetError(f"{self.root}: info.json counts {n_episodes} episodes, meta/episodes holds "
                               f"{len(ep_rows)} rows for them (episode indices {_short(seen)}; each must appear once)")
        self.episodes = [{k: v for k, v in r.items() if not k.startswith("stats/")} for r in ep_rows]
        # data files referenced by those episodes
        files = sorted({(int(r.get("data/chunk_index", 0)), int(r.get("data/file_index", 0))) for r in ep_rows})
        template = self.info.get("data_path", DATA_PATH)
        columns = [k for k in load if k not in mapped] + ["index", "episode_index", "frame_index", "task_index"]
        tables = []
        paths = []
        for c, f in files:
            path = self.root / template.format(chunk_index=c, file_index=f, episode_chunk=c, episode_index=f)
            if not path.exists():
                raise DatasetError(f"{self.root}: data file {path.relative_to(self.root)} referenced by meta/episodes is missing")
            try:
                schema_names = pq.read_schema(path).names
            except (pa.ArrowException, OSError) as exc:
                raise DatasetError(f"{self.root}: {path.relative_to(self.root)} is corrupt or unreadable "
                                   f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
            absent = [k for k in columns + list(mapped) if k not in schema_names]
            if absent:
                raise DatasetError(f"{path.relative_to(self.root)}: column {absent[0]!r} declared in info.json is missing")
            tables.append(read_parquet(path, self.root, columns=columns))
            paths.append(path)
        table = pa.concat_tables(tables) if tables else None
        n_total = int(self.info["total_frames"])
        if table is not None:
            index = table.column("index").to_numpy()
            if not np.array_equal(index, np.arange(len(index))):
                order = np.argsort(index, kind="stable")
                table = table.take(pa.array(order))
                index = index[order]
            keep = index < n_total  # frames past the committed total belong to an interrupted write
            if not keep.all():
                table = table.filter(pa.array(keep))
        self.num_frames = 0 if table is None else table.num_rows
        if self.num_frames != n_total:
            raise DatasetError(f"{self.root}: info.json counts {n_total} frames, data files hold {self.num_frames}")
        empty = np.zeros(0, np.int64)
        self.episode_index = empty if table is None else table.column("episode_index").to_numpy().astype(np.int64)
        self.frame_index = empty if table is None else table.column("frame_index").to_numpy().astype(np.int64)
        if table is not None:
            _check_episode_bounds(self.root, ep_rows, table.column("index").to_numpy(), self.episode_index,
                                  self.frame_index)
        self.task_index = empty if table is None else table.column("task_index").to_numpy().astype(np.int64)
        self.arrays: dict[str, np.ndarray] = {}
        self._images: dict[str, pa.ChunkedArray] = {}
        self.mapped: dict[str, Any] = {}
        if mapped and table is not None:
            from moss_core.data.mapped import map_feature

            for k in mapped:
                self.mapped[k] = map_feature(self.root, k, self.features[k], paths, self.num_frames)
        for k in load:
            ft = self.features[k]
            if table is None or k in self.mapped:
                continue
            if ft["dtype"] == "image":
                self._images[k] = table.column(k)
            else:
                self.arrays[k] = column_to_numpy(table.column(k), list(ft["shape"]), key=k)
        tasks_path = self.root / "meta/tasks.parquet"
        self.tasks: list[str] = []
        if tasks_path.exists():
            t = read_parquet(tasks_path, self.root)
            names = t.column("task").to_pylist() if "task" in t.column_names else t.column("__index_level_0__").to_pylist()
            idx = t.column("task_index").to_pylist()
            self.tasks = [""] * (max(idx) + 1 if idx else 0)
            for i, name in zip(idx, names):
                self.tasks[int(i)] = name
        self.stats: dict[str, dict[str, Any]] = _committed_stats(self.root, self.info, ep_rows, self.features)

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.num_frames

    def episode_bounds(self) -> np.ndarray:
        """[E, 2] int64 (dataset_from_index, dataset_to_index) per episode, in episode order."""
        return np.array([[e["dataset_from_index"], e["dataset_to_index"]] for e in self.episodes], dtype=np.int64).reshape(-1, 2)

    def frames(self, key: str, rows: np.ndarray) -> np.ndarray:
        """Numeric feature ``key`` at dataset rows ``rows`` [B] -> [B, *shape], loaded or memory-mapped."""
        if key in self.mapped and self.features[key]["dtype"] != "image":
            return self.mapped[key][rows]
        if key not in self.arrays:
            raise DatasetError(f"no numeric feature '{key}' loaded; loaded: "
                               f"{', '.join(sorted([*self.arrays, *self.mapped])) or '(none)'}")
        return self.arrays[key][rows]

    def image(self, key: str, index: int) -> np.ndarray:
        """Frame ``index`` of image feature ``key`` -> uint8 [h, w, c]."""
        if key in self.mapped:
            return self.mapped[key].image(int(index))
        if key not in self._images:
            raise DatasetError(f"no image feature '{key}' loaded; loaded images: {', '.join(sorted(self._images)) or '(none)'}")
        return decode_image(self._images[key][int(index)].as_py(), self.root)

    def task(self, index: int) -> str:
        return self.tasks[int(self.task_index[int(index)])]
