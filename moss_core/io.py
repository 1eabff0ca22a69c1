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

Released checkpoints (safetensors, one file or shards + index) are found by
``resolve_safetensors`` and written by ``write_sharded``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safetensors.torch import save_file
from torch import Tensor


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


def append_json_line(target: str | os.PathLike, obj: Any) -> Path:
    """Append ``obj`` as one JSON line to a log (metrics, validation curves), flushed and fsync-ed.

    Not atomic like the writers above: a kill mid-write can leave a partial last line, which
    the readers of these logs skip; a resumed run drops the lines past its checkpoint."""
    line = json.dumps(obj) + "\n"
    with open(target, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())
    return Path(target)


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


# -- safetensors file sets (released checkpoints: one file, or shards + an index) ---------------
SAFETENSORS_SINGLE = "model.safetensors"
SAFETENSORS_INDEX = "model.safetensors.index.json"
_SHARD = re.compile(r"model-\d{5}-of-\d{5}\.safetensors")
#: pickle checkpoints (torch.save): refused, they can run code when read
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl")


def pickle_refusal(path: Path) -> CheckpointError:
    """The one-line refusal of a pickle checkpoint, with the conversion command."""
    return CheckpointError(
        f"{path} is a pickle checkpoint ({path.suffix}); moss reads safetensors only. Convert it once with: "
        f"python -c \"import torch; from safetensors.torch import save_file; "
        f"save_file(torch.load('{path}', weights_only=True), '{path.with_suffix('.safetensors')}')\""
    )


@dataclass
class SafetensorsFiles:
    """Where a checkpoint's tensors are.

    files:      the .safetensors files to read, each once, sorted
    weight_map: tensor key -> file, from a shard index (None for a single file or a folder
                of loose files)
    folder:     the folder the checkpoint lives in (where its config.json would be)
    """

    files: list[Path]
    weight_map: dict[str, Path] | None
    folder: Path


def resolve_safetensors(path: str | os.PathLike) -> SafetensorsFiles:
    """A ``.safetensors`` file, a shard index (``*.index.json``) or a folder -> its file set.

    A folder is read by the first of: ``model.safetensors.index.json``, ``model.safetensors``,
    every ``*.safetensors`` in it.  The index goes first because an older writer could leave
    a stale single file beside a newer sharded save (``write_sharded`` now removes it).
    Raises CheckpointError naming the path: absent, not one of these, an index without a
    ``weight_map``, or naming shards that do not exist."""
    path = Path(path)
    if path.is_dir():
        if (path / SAFETENSORS_INDEX).exists():
            return resolve_safetensors(path / SAFETENSORS_INDEX)
        if (path / SAFETENSORS_SINGLE).exists():
            return SafetensorsFiles([path / SAFETENSORS_SINGLE], None, path)
        found = sorted(path.glob("*.safetensors"))
        pickles = sorted(f for f in path.iterdir() if f.suffix in PICKLE_SUFFIXES and f.is_file())
        if not found and pickles:
            raise pickle_refusal(pickles[0])
        if not found:
            raise CheckpointError(f"{path} holds no {SAFETENSORS_INDEX}, {SAFETENSORS_SINGLE} or *.safetensors file")
        return SafetensorsFiles(found, None, path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.name.endswith(".json"):
        try:
            weight_map = json.loads(path.read_text()).get("weight_map")
        except (json.JSONDecodeError, AttributeError) as exc:
            raise CheckpointError(f"shard index {path} is not a JSON object: {exc}") from None
        if not isinstance(weight_map, dict):
            raise CheckpointError(f"shard index {path} has no 'weight_map' object")
        mapped = {key: path.parent / name for key, name in weight_map.items()}
        files = sorted(set(mapped.values()))
        missing = [str(f) for f in files if not f.exists()]
        if missing:
            raise CheckpointError(f"shard(s) named in {path} are missing: {', '.join(missing)}")
        return SafetensorsFiles(files, mapped, path.parent)
    if path.suffix == ".safetensors":
        return SafetensorsFiles([path], None, path.parent)
    if path.suffix in PICKLE_SUFFIXES:
        raise pickle_refusal(path)
    raise CheckpointError(f"{path}: expected a .safetensors file, a *.index.json shard index or a folder")


def checkpoint_digest(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` over a checkpoint's safetensors files (each file's name and bytes, in
    sorted order) and its ``config.json`` when there is one: what a run records to say which
    weights it started from."""
    found = resolve_safetensors(path)
    digest = hashlib.sha256()
    config = found.folder / "config.json"
    for f in [*found.files, *([config] if config.is_file() else [])]:
        digest.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
    return "sha256:" + digest.hexdigest()


def write_sharded(tensors: dict[str, Tensor], folder: str | os.PathLike, max_shard_bytes: int | None = None,
                  metadata: dict[str, str] | None = None) -> list[Path]:
    """Write ``tensors`` (in their order) into ``folder`` as ``model.safetensors``, or, when they
    exceed ``max_shard_bytes``, as shards ``model-0000i-of-0000n.safetensors`` plus
    ``model.safetensors.index.json`` (``{"metadata": {"total_size"}, "weight_map"}``).

    Every file is written atomically; afterwards the folder holds one form only: the other
    form and any shard of an earlier save that this one did not write are removed.
    -> the written paths (shards first, then the index)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"format": "pt"} if metadata is None else metadata
    shards: list[dict[str, Tensor]] = [{}]
    size = 0
    for key, value in tensors.items():
        nbytes = value.numel() * value.element_size()
        if max_shard_bytes is not None and shards[-1] and size + nbytes > max_shard_bytes:
            shards.append({})
            size = 0
        shards[-1][key] = value
        size += nbytes
    written: list[Path] = []
    if len(shards) == 1:
        with atomic_path(folder / SAFETENSORS_SINGLE) as tmp:
            save_file(shards[0], str(tmp), metadata=meta)
        written.append(folder / SAFETENSORS_SINGLE)
    else:
        weight_map = {}
        for i, shard in enumerate(shards, 1):
            name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
            with atomic_path(folder / name) as tmp:
                save_file(shard, str(tmp), metadata=meta)
            weight_map.update({key: name for key in shard})
            written.append(folder / name)
        total = sum(v.numel() * v.element_size() for v in tensors.values())
        written.append(atomic_write_json(folder / SAFETENSORS_INDEX, {"metadata": {"total_size": total},
                                                                      "weight_map": weight_map}))
    keep = set(written)
    stale = [folder / SAFETENSORS_INDEX, folder / SAFETENSORS_SINGLE]
    stale += [f for f in folder.iterdir() if _SHARD.fullmatch(f.name)]
    for f in stale:
        if f not in keep and f.exists():
            f.unlink()
    return written
