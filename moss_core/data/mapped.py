"""Per-frame columns read through memory maps, not held in memory (cached VLM features, camera frames).

``observation.vlm_features`` (``moss features``: fp16 [S, Dh] per frame, ~3 MB a frame for pi0
at full size) does not fit in memory for a real dataset, and parquet cannot hand out single
rows: it decodes whole pages.  ``MappedColumn`` converts each data file's column once into an
uncompressed ``.npy`` (rows in the file's order), streaming ``batch_rows`` rows at a time, and
afterwards reads rows through ``np.load(mmap_mode="r")``: the process keeps no copy of the
column, only the maps; the OS pages in the rows a batch asks for.

    cache   DATASET/.moss-cache/<data file stem>.<key>.<digest>.npy   (or $MOSS_CACHE_DIR/<dataset hash>/)
    digest  sha256 of (data file path in the dataset, size, mtime_ns, parquet footer, key, dtype, shape)

A data file rewritten (``moss features --replace``, a dataset copied over) gets a new digest and
a new cache file; the stale one for the same file and key is removed when the new one is made.
Cache files are written through ``moss_core.io.atomic_path`` (a killed conversion leaves no
half file).  Values are checked finite while converting: a NaN/inf is a DatasetError naming the
column and the dataset row.

Camera frames (``image`` features: PNG bytes per frame) are mapped the same way by
``MappedImages``, into an uncompressed Arrow IPC file read through ``pyarrow.memory_map``
(zero-copy: the PNG bytes stay in the OS's page cache; a frame is decoded when asked for).

Only the dataset rows info.json commits are addressed (a frame past ``total_frames`` in a file
belongs to an interrupted write and is never returned).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from moss_core.data.cells import DatasetError, column_to_numpy, decode_image
from moss_core.io import atomic_path

CACHE_DIR = ".moss-cache"
CACHE_ENV = "MOSS_CACHE_DIR"
#: bytes of decoded rows held at once while converting a data file
BUILD_BYTES = 64 << 20


def cache_folder(root: Path) -> Path:
    """Where a dataset's mapped columns live: ``$MOSS_CACHE_DIR/<hash of the dataset path>`` if set, else in it."""
    base = os.environ.get(CACHE_ENV)
    if base:
        return Path(base) / hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16]
    return root / CACHE_DIR


def _footer(path: Path) -> bytes:
    """The parquet footer (schema, row groups, column statistics): changes with the content."""
    with open(path, "rb") as fh:
        fh.seek(-8, os.SEEK_END)
        length = int.from_bytes(fh.read(4), "little")
        fh.seek(-8 - length, os.SEEK_END)
        return fh.read(length)


def map_feature(root: Path, key: str, feature: Mapping[str, Any], files: list[Path], num_frames: int):
    """The mapped reader for ``feature``: MappedImages for an ``image``, else MappedColumn."""
    cls = MappedImages if feature["dtype"] == "image" else MappedColumn
    return cls(root, key, feature, files, num_frames)


class _PerFile:
    """A feature of every committed frame, one cache file per data file; dataset row -> (file, row)."""

    suffix = ""

    def __init__(self, root: Path, key: str, feature: Mapping[str, Any], files: list[Path], num_frames: int,
                 batch_rows: int | None = None):
        self.root, self.key, self.feature = Path(root), key, feature
        self.batch_rows = batch_rows or self.default_batch_rows()
        self.largest_batch_rows = 0
        self.num_frames = num_frames
        self.maps: list[Any] = []
        self._file = np.full(num_frames, -1, np.int32)  # dataset row -> file number
        self._pos = np.zeros(num_frames, np.int64)  # dataset row -> row in that file
        for i, path in enumerate(files):
            index = pq.read_table(path, columns=["index"]).column("index").to_numpy()
            target = self._cache_path(path)
            if not target.exists():
                try:
                    source = pq.ParquetFile(path)
                except (pa.ArrowException, OSError) as exc:
                    raise DatasetError(f"{self.root}: {path.relative_to(self.root)} is corrupt or unreadable "
                                       f"({type(exc).__name__})") from None
                self._convert(source, path, target, index)
                _drop_stale(target)
            self.maps.append(self._open(target, len(index)))
            keep = index < num_frames  # past total_frames: an interrupted write's frames
            self._file[index[keep]] = i
            self._pos[index[keep]] = np.flatnonzero(keep)
        if (self._file < 0).any():
            row = int(np.flatnonzero(self._file < 0)[0])
            raise DatasetError(f"{self.root}: no data file holds dataset row {row} of '{key}'")

    def __len__(self) -> int:
        return self.num_frames

    def default_batch_rows(self) -> int:
        return 256

    def _batches(self, source: pq.ParquetFile):
        for batch in source.iter_batches(batch_size=self.batch_rows, columns=[self.key]):
            self.largest_batch_rows = max(self.largest_batch_rows, batch.num_rows)
            yield batch

    def _cache_path(self, path: Path) -> Path:
        st = path.stat()
        digest = hashlib.sha256()
        for part in (str(path.relative_to(self.root)), st.st_size, st.st_mtime_ns, self.key,
                     json.dumps(dict(self.feature), sort_keys=True, default=str)):
            digest.update(repr(part).encode())
        digest.update(_footer(path))
        return cache_folder(self.root) / f"{path.stem}.{path.parent.name}.{self.key}.{digest.hexdigest()[:20]}{self.suffix}"

    def _convert(self, source: pq.ParquetFile, path: Path, target: Path, index: np.ndarray) -> None:
        raise NotImplementedError

    def _open(self, target: Path, rows: int):
        raise NotImplementedError


def _drop_stale(target: Path) -> None:
    """Remove cache files of the same data file and key under another digest."""
    same, suffix = target.name.rsplit(".", 2)[0], target.suffix
    for old in target.parent.glob(f"*{suffix}"):
        if old != target and old.name.rsplit(".", 2)[0] == same:
            old.unlink(missing_ok=True)


class MappedColumn(_PerFile):
    """One numeric feature of every committed frame, memory-mapped per data file.

    column[rows] -> np.ndarray [len(rows), *shape] (a copy of just those rows); len(column) = N.
    ``maps`` are the per-file ``np.memmap`` arrays [n_file, *shape]; ``largest_batch_rows`` is the
    most rows decoded at once while converting (bounded by ``batch_rows``).
    """

    suffix = ".npy"

    def __init__(self, root: Path, key: str, feature: Mapping[str, Any], files: list[Path], num_frames: int,
                 batch_rows: int | None = None):
        self.shape = tuple(int(n) for n in feature["shape"])
        dtype = feature["dtype"]
        if dtype in ("image", "video", "string"):
            raise DatasetError(f"feature '{key}' is {dtype}; only numeric features map to a column of numbers")
        self.dtype = np.dtype(dtype)
        super().__init__(root, key, feature, files, num_frames, batch_rows)

    def default_batch_rows(self) -> int:
        return max(1, BUILD_BYTES // max(1, int(np.prod(self.shape)) * self.dtype.itemsize))

    def __getitem__(self, rows) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        flat = rows.reshape(-1)
        out = np.empty((len(flat), *self.shape), self.dtype)
        files = self._file[flat]
        for i in np.unique(files):
            sel = np.flatnonzero(files == i)
            out[sel] = self.maps[int(i)][self._pos[flat[sel]]]
        return out.reshape(*rows.shape, *self.shape)

    def _open(self, target: Path, rows: int) -> np.memmap:
        mapped = np.load(target, mmap_mode="r")
        if mapped.shape != (rows, *self.shape) or mapped.dtype != self.dtype:
            raise DatasetError(f"{target}: cached '{self.key}' is {mapped.dtype} {list(mapped.shape)}, the data file "
                               f"holds {self.dtype} {[rows, *self.shape]}; delete the file to rebuild it")
        return mapped

    def _convert(self, source: pq.ParquetFile, path: Path, target: Path, index: np.ndarray) -> None:
        """Stream the parquet column into an uncompressed .npy, ``batch_rows`` rows at a time."""
        rows = len(index)
        with atomic_path(target) as tmp:
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=self.dtype, shape=(rows, *self.shape))
            at = 0
            for batch in self._batches(source):
                n = batch.num_rows
                values = column_to_numpy(batch.column(0), list(self.shape), key=self.key)
                if np.issubdtype(self.dtype, np.floating):
                    bad = ~np.isfinite(values.reshape(n, -1)).all(axis=1)
                    if bad.any():
                        row = int(index[at + int(np.flatnonzero(bad)[0])])
                        raise DatasetError(f"non-finite value (NaN/inf) in '{self.key}' at dataset row {row} "
                                           f"({path.relative_to(self.root)})")
                out[at:at + n] = values
                at += n
            out.flush()
            del out
            if at != rows:
                raise DatasetError(f"{path.relative_to(self.root)}: '{self.key}' holds {at} rows, 'index' {rows}")


class MappedImages(_PerFile):
    """One ``image`` feature (PNG bytes per frame) of every committed frame, in Arrow IPC files read
    through ``pyarrow.memory_map`` (zero-copy).  image(row) -> uint8 [h, w, c], decoded on demand;
    ``maps`` are the per-file memory-mapped columns."""

    suffix = ".arrow"

    def __init__(self, root: Path, key: str, feature: Mapping[str, Any], files: list[Path], num_frames: int,
                 batch_rows: int | None = None):
        if feature["dtype"] != "image":
            raise DatasetError(f"feature '{key}' is {feature['dtype']}, not image")
        super().__init__(root, key, feature, files, num_frames, batch_rows)

    def _convert(self, source: pq.ParquetFile, path: Path, target: Path, index: np.ndarray) -> None:
        schema = pa.schema([source.schema_arrow.field(self.key)])
        rows = 0
        with atomic_path(target) as tmp:
            with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, schema) as writer:
                for batch in self._batches(source):
                    writer.write_batch(batch)
                    rows += batch.num_rows
        if rows != len(index):
            raise DatasetError(f"{path.relative_to(self.root)}: '{self.key}' holds {rows} rows, 'index' {len(index)}")

    def _open(self, target: Path, rows: int) -> pa.ChunkedArray:
        column = pa.ipc.open_file(pa.memory_map(str(target), "r")).read_all().column(0)
        if len(column) != rows:
            raise DatasetError(f"{target}: cached '{self.key}' holds {len(column)} frames, the data file {rows}; "
                               "delete the file to rebuild it")
        return column

    def cell(self, row: int) -> Any:
        """The stored cell ({bytes, path}) of dataset row ``row``."""
        return self.maps[int(self._file[row])][int(self._pos[row])].as_py()

    def image(self, row: int) -> np.ndarray:

        return decode_image(self.cell(row), self.root)
