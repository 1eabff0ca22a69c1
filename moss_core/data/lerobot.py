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

Commit point: ``meta/info.json`` is written last, by rename.  A reader trusts only the
episodes that info.json counts and the data files those episodes reference, so a writer
killed half-way leaves the previous dataset intact (plus an ignorable temp file).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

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


class DatasetError(ValueError):
    """A dataset that is missing, malformed or disagrees with what was asked; names the key."""


# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _atomic_write_json(path: Path, obj: Any) -> None:
    _atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def _atomic_write_table(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _normalise_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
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


def _arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return t
    for s in reversed(shape):
        t = pa.list_(t, s)
    return t


def _fixed_list_array(values: np.ndarray, shape: list[int]) -> pa.Array:
    """values [N, *shape] -> nested fixed-size-list array of length N (scalar column for [1])."""
    n = values.shape[0]
    if list(shape) == [1]:
        return pa.array(values.reshape(n))
    arr: pa.Array = pa.array(values.reshape(-1))
    for s in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, s)
    return arr


def _encode_png(img: np.ndarray) -> bytes:
    from PIL import Image

    if img.dtype != np.uint8:
        raise DatasetError(f"image frames must be uint8 [h, w, c], got {img.dtype}")
    buf = io.BytesIO()
    Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _decode_image(cell: Mapping[str, Any] | None, root: Path) -> np.ndarray:
    from PIL import Image

    if cell is None:
        raise DatasetError("image cell is null")
    data = cell.get("bytes")
    if data is None:
        path = cell.get("path")
        if not path:
            raise DatasetError("image cell has neither bytes nor path")
        data = (root / path).read_bytes()
    img = np.asarray(Image.open(io.BytesIO(data)))
    return img[..., None] if img.ndim == 2 else img


def column_to_numpy(col: pa.ChunkedArray | pa.Array, shape: list[int], key: str = "?") -> np.ndarray:
    """A numeric parquet column (scalar, list, fixed-size list, nested) -> array [N, *shape]."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr.type, pa.ExtensionType):
        arr = arr.storage
    n = len(arr)
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        arr = arr.flatten()
    if arr.null_count:
        raise DatasetError(f"column '{key}' holds {arr.null_count} null values")
    values = np.array(arr.to_numpy(zero_copy_only=False))  # writable copy, owned by numpy
    size = int(np.prod(shape))
    if values.size != n * size:
        per_row = values.size / max(n, 1)
        raise DatasetError(
            f"column '{key}': info.json declares shape {list(shape)} ({size} values per frame), "
            f"the parquet holds {per_row:g} per frame"
        )
    return values.reshape(n, *shape)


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

    def __init__(self, root: Path, info: dict[str, Any], check_finite: bool):
        self.root = root
        self.info = info
        self.features = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
        self.fps = float(info["fps"])
        self.check_finite = check_finite
        self._episode_base = int(info["total_episodes"])
        self._frame_base = int(info["total_frames"])
        self._tasks: dict[str, int] = {}
        self._stats: dict[str, RunningStats] = {}
        if (root / "meta/tasks.parquet").exists():
            t = pq.read_table(root / "meta/tasks.parquet").to_pydict()
            self._tasks = dict(zip(t["task"], (int(i) for i in t["task_index"])))
        if (root / "meta/stats.json").exists():
            old = json.loads((root / "meta/stats.json").read_text())
            self._stats = {k: RunningStats.from_json(v) for k, v in old.items() if k in self.features}
        self._file_index = self._next_file_index()
        self._data_path = root / DATA_PATH.format(chunk_index=self._file_index // CHUNKS_SIZE,
                                                  file_index=self._file_index % CHUNKS_SIZE)
        self._data_tmp = self._data_path.with_name(f".{self._data_path.name}.tmp")
        self._schema = pa.schema(
            [(k, _arrow_type(ft)) for k, ft in self.features.items()]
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
        feats = _normalise_features(features)
        info_path = root / "meta/info.json"
        if info_path.exists():
            if not append:
                raise DatasetError(f"{root} already holds a dataset (meta/info.json); pass append=True to add episodes")
            info = json.loads(info_path.read_text())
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
        else:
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
        return cls(root, info, check_finite)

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
                columns[k] = pa.array([{"bytes": _encode_png(img), "path": None} for img in values],
                                      type=_arrow_type(ft))
            else:
                columns[k] = _fixed_list_array(values, ft["shape"])
            if ft["dtype"] != "bool":
                ep_stats[k] = _stats_of(ft, values)
        frame_index = np.arange(n, dtype=np.int64)
        columns["timestamp"] = pa.array((frame_index / self.fps).astype(np.float32))
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(n, ep, dtype=np.int64))
        columns["index"] = pa.array(start + frame_index)
        columns["task_index"] = pa.array(np.array([self._tasks[t] for t in self._frame_tasks], dtype=np.int64))
        table = pa.Table.from_pydict(columns, schema=self._schema)
        if self._pq is None:
            self._data_tmp.parent.mkdir(parents=True, exist_ok=True)
            self._pq = pq.ParquetWriter(self._data_tmp, self._schema)
        self._pq.write_table(table)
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
        """Commit: data file, episodes file, tasks, stats, then info.json.  Unsaved frames are dropped."""
        if self._closed:
            return self.root
        self._closed = True
        if self._pq is None:  # nothing written this session
            if not (self.root / "meta/info.json").exists():
                _atomic_write_json(self.root / "meta/info.json", self.info)
            return self.root
        self._pq.close()
        os.replace(self._data_tmp, self._data_path)
        ep_path = self.root / EPISODES_PATH.format(chunk_index=self._file_index // CHUNKS_SIZE,
                                                   file_index=self._file_index % CHUNKS_SIZE)
        _atomic_write_table(ep_path, _episodes_table(self._episodes))
        tasks = sorted(self._tasks.items(), key=lambda kv: kv[1])
        _atomic_write_table(self.root / "meta/tasks.parquet",
                            pa.table({"task_index": pa.array([i for _, i in tasks], pa.int64()),
                                      "task": pa.array([t for t, _ in tasks], pa.string())}))
        _atomic_write_json(self.root / "meta/stats.json", {k: s.to_json() for k, s in self._stats.items()})
        info = dict(self.info)
        info["total_episodes"] = self.num_episodes
        info["total_frames"] = self._frame_base + self._n_written
        info["total_tasks"] = len(self._tasks)
        info["splits"] = {"train": f"0:{self.num_episodes}"}
        _atomic_write_json(self.root / "meta/info.json", info)
        return self.root

    def __enter__(self) -> "LeRobotWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._pq is not None:  # an error: leave the committed dataset as it was
            self._pq.close()
            self._data_tmp.unlink(missing_ok=True)
            self._closed = True


def _episodes_table(records: list[dict[str, Any]]) -> pa.Table:
    keys: list[str] = []
    for r in records:
        keys.extend(k for k in r if k not in keys)
    return pa.table({k: pa.array([r.get(k) for r in records]) for k in keys})


# ---------------------------------------------------------------------------------------------
# reader
# ---------------------------------------------------------------------------------------------
class LeRobotDataset:
    """A LeRobot v3.0 dataset in memory: numeric features as numpy, images decoded on demand.

    ``keys`` limits what is loaded (default: every feature).  Attributes:
        features  {key: {dtype, shape, names}} from info.json (default columns excluded)
        arrays    {key: np.ndarray [N, *shape]} numeric features of all frames
        episode_index, frame_index, task_index  [N] int64
        episodes  list of per-episode dicts (episode_index, length, from/to, tasks, meta columns)
        tasks     list[str] by task_index;  stats {key: {mean, std, min, max, count}}
    """

    def __init__(self, root: str | Path, keys: list[str] | None = None):
        self.root = Path(root)
        info_path = self.root / "meta/info.json"
        if not info_path.exists():
            raise DatasetError(f"{self.root} is not a LeRobot dataset: meta/info.json is missing")
        self.info = json.loads(info_path.read_text())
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
        for k in load:
            if self.features[k]["dtype"] == "video":
                raise DatasetError(
                    f"feature '{k}' is stored as video (mp4); moss reads 'image' features from the parquet only"
                )
        # episodes: only those counted by info.json (the commit point)
        n_episodes = int(self.info["total_episodes"])
        ep_files = sorted((self.root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files and n_episodes:
            raise DatasetError(f"{self.root}: meta/episodes/chunk-*/file-*.parquet missing")
        ep_rows: list[dict[str, Any]] = []
        for p in ep_files:
            ep_rows.extend(pq.read_table(p).to_pylist())
        ep_rows = sorted((r for r in ep_rows if int(r["episode_index"]) < n_episodes), key=lambda r: r["episode_index"])
        if len(ep_rows) != n_episodes:
            raise DatasetError(f"{self.root}: info.json counts {n_episodes} episodes, meta/episodes holds {len(ep_rows)}")
        self.episodes = [{k: v for k, v in r.items() if not k.startswith("stats/")} for r in ep_rows]
        # data files referenced by those episodes
        files = sorted({(int(r.get("data/chunk_index", 0)), int(r.get("data/file_index", 0))) for r in ep_rows})
        template = self.info.get("data_path", DATA_PATH)
        columns = [k for k in load] + ["index", "episode_index", "frame_index", "task_index"]
        tables = []
        for c, f in files:
            path = self.root / template.format(chunk_index=c, file_index=f, episode_chunk=c, episode_index=f)
            if not path.exists():
                raise DatasetError(f"{self.root}: data file {path.relative_to(self.root)} referenced by meta/episodes is missing")
            schema_names = pq.read_schema(path).names
            absent = [k for k in columns if k not in schema_names]
            if absent:
                raise DatasetError(f"{path.relative_to(self.root)}: column {absent[0]!r} declared in info.json is missing")
            tables.append(pq.read_table(path, columns=columns))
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
        self.task_index = empty if table is None else table.column("task_index").to_numpy().astype(np.int64)
        self.arrays: dict[str, np.ndarray] = {}
        self._images: dict[str, pa.ChunkedArray] = {}
        for k in load:
            ft = self.features[k]
            if table is None:
                continue
            if ft["dtype"] == "image":
                self._images[k] = table.column(k)
            else:
                self.arrays[k] = column_to_numpy(table.column(k), list(ft["shape"]), key=k)
        tasks_path = self.root / "meta/tasks.parquet"
        self.tasks: list[str] = []
        if tasks_path.exists():
            t = pq.read_table(tasks_path)
            names = t.column("task").to_pylist() if "task" in t.column_names else t.column("__index_level_0__").to_pylist()
            idx = t.column("task_index").to_pylist()
            self.tasks = [""] * (max(idx) + 1 if idx else 0)
            for i, name in zip(idx, names):
                self.tasks[int(i)] = name
        stats_path = self.root / "meta/stats.json"
        self.stats: dict[str, dict[str, Any]] = json.loads(stats_path.read_text()) if stats_path.exists() else {}

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.num_frames

    def episode_bounds(self) -> np.ndarray:
        """[E, 2] int64 (dataset_from_index, dataset_to_index) per episode, in episode order."""
        return np.array([[e["dataset_from_index"], e["dataset_to_index"]] for e in self.episodes], dtype=np.int64).reshape(-1, 2)

    def image(self, key: str, index: int) -> np.ndarray:
        """Frame ``index`` of image feature ``key`` -> uint8 [h, w, c]."""
        if key not in self._images:
            raise DatasetError(f"no image feature '{key}' loaded; loaded images: {', '.join(sorted(self._images)) or '(none)'}")
        return _decode_image(self._images[key][int(index)].as_py(), self.root)

    def task(self, index: int) -> str:
        return self.tasks[int(self.task_index[int(index)])]
