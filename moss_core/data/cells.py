"""How a feature's values live in parquet cells, both ways, and the one dataset error.

A numeric feature of shape ``[d1, d2, ...]`` is a nested fixed-size list (a scalar column for
``[1]``); a camera frame is a ``{bytes: PNG, path}`` struct.  ``fixed_list_array`` /
``encode_png`` write them, ``column_to_numpy`` (``[N, *shape]``) / ``decode_image``
(``[H, W, C]``) read them back.  Shared by the dataset writer and reader
(``moss_core.data.lerobot``), the memory-mapped reader (``moss_core.data.mapped``) and the
derived-column writer (``moss_core.data.columns``), so none reaches into another's privates.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


class DatasetError(ValueError):
    """A dataset that is missing, malformed or disagrees with what was asked; names the key."""



def arrow_type(ft: Mapping[str, Any]) -> pa.DataType:
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    shape = list(ft["shape"])
    if shape == [1]:
        return t
    for s in reversed(shape):
        t = pa.list_(t, s)
    return t


def fixed_list_array(values: np.ndarray, shape: list[int]) -> pa.Array:
    """values [N, *shape] -> nested fixed-size-list array of length N (scalar column for [1])."""
    n = values.shape[0]
    if list(shape) == [1]:
        return pa.array(values.reshape(n))
    arr: pa.Array = pa.array(values.reshape(-1))
    for s in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, s)
    return arr


def encode_png(img: np.ndarray) -> bytes:
    from PIL import Image

    if img.dtype != np.uint8:
        raise DatasetError(f"image frames must be uint8 [h, w, c], got {img.dtype}")
    buf = io.BytesIO()
    Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def column_to_numpy(col: pa.ChunkedArray | pa.Array, shape: list[int], key: str = "?") -> np.ndarray:
    """A numeric parquet column (scalar, list, fixed-size list, nested) -> array [N, *shape]."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if isinstance(arr.type, pa.ExtensionType):
        arr = arr.storage
    n = len(arr)
    rows = np.arange(n)  # the dataset row of each element at the current nesting level
    level = 0
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        if arr.null_count:
            raise DatasetError(f"column '{key}' holds {arr.null_count} null lists")
        lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        if level < len(shape):
            wrong = np.flatnonzero(lengths != shape[level])
            if wrong.size:
                r = int(rows[wrong[0]])
                raise DatasetError(f"column '{key}': row {r} holds {int(lengths[wrong[0]])} values where info.json "
                                   f"declares shape {list(shape)} ({len(np.unique(rows[wrong]))} bad rows)")
        rows = np.repeat(rows, lengths)
        arr = arr.flatten()
        level += 1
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


def decode_image(cell: Mapping[str, Any] | None, root: Path) -> np.ndarray:
    """An image cell (PNG bytes, or a path relative to the dataset root) -> uint8 [H, W, C]."""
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
