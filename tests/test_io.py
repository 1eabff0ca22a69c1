"""moss_core.io's released-checkpoint helpers: which files a path names (and in what
precedence), and a sharded writer that leaves exactly one form of the checkpoint behind."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from moss_core.io import (
    SAFETENSORS_INDEX,
    SAFETENSORS_SINGLE,
    CheckpointError,
    resolve_safetensors,
    write_sharded,
)


def tensors(n: int, width: int = 64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(n)
    return {f"layer.{i}.weight": torch.randn(width, generator=g) for i in range(n)}


def read_all(path) -> dict[str, torch.Tensor]:
    out = {}
    for f in resolve_safetensors(path).files:
        out.update(load_file(str(f)))
    return out


def shard_budget(t: dict[str, torch.Tensor], per_shard: int) -> int:
    """A max_shard_bytes that puts ``per_shard`` tensors of t in each shard."""
    one = next(iter(t.values()))
    return per_shard * one.numel() * one.element_size()


def test_a_folder_prefers_the_index_then_the_single_file_then_loose_files(tmp_path):
    t = tensors(6)
    write_sharded(t, tmp_path, max_shard_bytes=shard_budget(t, 2))
    stale = {"stale.weight": torch.zeros(3)}
    save_file(stale, str(tmp_path / SAFETENSORS_SINGLE))  # an older writer's leftover
    found = resolve_safetensors(tmp_path)
    assert SAFETENSORS_SINGLE not in {f.name for f in found.files} and len(found.files) == 3
    assert found.weight_map is not None and set(found.weight_map) == set(t)
    (tmp_path / SAFETENSORS_INDEX).unlink()
    assert [f.name for f in resolve_safetensors(tmp_path).files] == [SAFETENSORS_SINGLE]
    (tmp_path / SAFETENSORS_SINGLE).unlink()
    loose = resolve_safetensors(tmp_path)
    assert loose.weight_map is None and len(loose.files) == 3 and loose.folder == tmp_path
    # a file and an index name themselves whatever the folder holds
    one = sorted(tmp_path.glob("*.safetensors"))[0]
    assert resolve_safetensors(one).files == [one]


def test_unresolvable_paths_are_one_line_errors_naming_the_path(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        resolve_safetensors(tmp_path / "nope.safetensors")
    with pytest.raises(CheckpointError, match=r"holds no model\.safetensors\.index\.json"):
        resolve_safetensors(tmp_path)
    (tmp_path / "weights.npz").write_bytes(b"")
    with pytest.raises(CheckpointError, match="expected a .safetensors file"):
        resolve_safetensors(tmp_path / "weights.npz")
    (tmp_path / "weights.bin").write_bytes(b"")  # pickle: refused with how to convert it
    with pytest.raises(CheckpointError, match="pickle"):
        resolve_safetensors(tmp_path / "weights.bin")
    (tmp_path / "weights.bin").unlink()
    (tmp_path / "weights.npz").unlink()
    index = tmp_path / SAFETENSORS_INDEX
    index.write_text(json.dumps({"metadata": {}}))
    with pytest.raises(CheckpointError, match="no 'weight_map'"):
        resolve_safetensors(index)
    index.write_text(json.dumps({"weight_map": {"a": "model-00001-of-00002.safetensors"}}))
    with pytest.raises(CheckpointError, match="model-00001-of-00002.safetensors") as err:
        resolve_safetensors(tmp_path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("second_shards", [1, 2])
def test_rewriting_a_folder_removes_stale_shards(tmp_path, second_shards):
    big = tensors(8)
    first = write_sharded(big, tmp_path, max_shard_bytes=shard_budget(big, 2))  # 4 shards + index
    assert len(first) == 5
    small = tensors(4)
    budget = None if second_shards == 1 else shard_budget(small, 2)
    second = write_sharded(small, tmp_path, max_shard_bytes=budget)
    on_disk = {f for f in tmp_path.iterdir() if not f.name.startswith(".")}
    assert on_disk == set(second)  # nothing of the first save is left, no temp files
    assert (tmp_path / SAFETENSORS_INDEX).exists() == (second_shards > 1)
    again = read_all(tmp_path)
    assert set(again) == set(small) and all(torch.equal(again[k], v) for k, v in small.items())


def test_shards_keep_the_given_key_order_and_the_index_totals_the_bytes(tmp_path):
    t = tensors(5)
    order = list(reversed(t))
    write_sharded({k: t[k] for k in order}, tmp_path, max_shard_bytes=shard_budget(t, 2))
    index = json.loads((tmp_path / SAFETENSORS_INDEX).read_text())
    assert list(index["weight_map"]) == order
    assert index["metadata"]["total_size"] == sum(v.numel() * v.element_size() for v in t.values())
    assert sorted(set(index["weight_map"].values())) == [f"model-0000{i}-of-00003.safetensors" for i in (1, 2, 3)]
