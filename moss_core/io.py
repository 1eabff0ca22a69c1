"""The one IO layer: atomic writes and the one checkpoint error type.

Every file moss writes (datasets, run folders, saved models, results, caches) goes
through here, so there is one behaviour to reason about after a kill or a full disk:

* a temp file with a **unique** name (pid + random suffix) in the target's own folder,
  so two writers never share a temp file and the final ``os.replace`` is atomic;
* flushed and ``fsync``-ed before the rename, the folder ``fsync``-ed after, so what a
  reader sees after a crash is the old file or the new one, never a prefix;
* on any failure the temp file is removed and the target is left as it was.

``atomic_path(target)`` serves writers that insist on a path of their own (pyarrow,
``safetensors.torch.save_file``); ``atomic_dir(target)`` does the same for a folder.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any


class CheckpointError(ValueError):
    """A model file, run folder or released checkpoint that cannot be read as asked (one line, names the file)."""


def temp_name(target: Path) -> Path:
    """A hidden sibling of ``target`` that no other writer (thread or process) will pick."""
    return target.with_name(f".{target.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path to write ``target`` through; it becomes ``target`` only if the block succeeds.

    >>> with atomic_path(out / "data.parquet") as tmp:
    ...     pq.write_table(table, tmp)
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(target)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(target.parent)


def atomic_write_bytes(target: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return Path(target)


def atomic_write_text(target: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(target, text.encode("utf-8"))


def atomic_write_json(target: str | os.PathLike, obj: Any, *, indent: int | None = 2, sort_keys: bool = False) -> Path:
    return atomic_write_text(target, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")


@contextlib.contextmanager
def atomic_dir(target: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temp folder; on success it replaces ``target`` whole (an old ``target`` is moved aside, then removed).

    A kill leaves either the old folder, or the new one, or (between the two renames) the
    old one under ``.<name>.<pid>-<hex>.old`` beside an absent target; never a half-written target.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(target)
    tmp.mkdir()
    try:
        yield tmp
        for f in tmp.rglob("*"):
            if f.is_file():
                _fsync_file(f)
        old = None
        if target.exists():
            old = tmp.with_suffix(".old")
            os.replace(target, old)
        os.replace(tmp, target)
        fsync_dir(target.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
