"""Cached VLM features (and camera frames) are memory-mapped by the training reader, never held
in memory whole (issue 14 item 3): the reader keeps per-file maps and an index, converts a data
file once, a batch of rows at a time, and hands out exactly the stored rows; features get no
normalisation."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch

from moss_core.data import mapped
from moss_core.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter
from moss_core.features import FEATURES_KEY, MASK_KEY, compute_features
from tests.test_features import data_files, write_dataset

KEYS = [FEATURES_KEY, MASK_KEY]


@pytest.fixture
def featured(tmp_path):
    """15 frames in 2 data files (10 + 5), with image-backbone features [29, 16] fp16."""
    root = write_dataset(tmp_path / "d")
    compute_features(root, "image", {"channels": 8}, dim=16, batch_size=4)
    return root


def resident_bytes(column: mapped.MappedColumn) -> int:
    """Bytes of array data the column object itself holds (its maps are the OS's pages, not counted)."""
    return sum(v.nbytes for v in vars(column).values() if isinstance(v, np.ndarray) and not isinstance(v, np.memmap))


def test_reader_maps_the_column_and_keeps_no_copy(featured, monkeypatch):
    row_bytes = 29 * 16 * 2
    monkeypatch.setattr(mapped, "BUILD_BYTES", 3 * row_bytes)  # convert 3 rows at a time
    eager = LeRobotDataset(featured)  # the old way: the whole column in memory
    ds = LeRobotDataset(featured, keys=KEYS, mapped=KEYS)
    col = ds.mapped[FEATURES_KEY]
    assert FEATURES_KEY not in ds.arrays and MASK_KEY not in ds.arrays
    assert len(col.maps) == len(data_files(featured)) == 2 and all(isinstance(m, np.memmap) for m in col.maps)
    assert 0 < col.largest_batch_rows <= 3 < max(len(m) for m in col.maps)  # never a whole file decoded at once
    # what the reader keeps: per-frame index tables, far below one frame of features per frame
    assert resident_bytes(col) <= 16 * len(ds) < eager.arrays[FEATURES_KEY].nbytes // 50
    rows = np.random.default_rng(0).permutation(len(ds))[:9]  # across both files, out of order
    got = ds.frames(FEATURES_KEY, rows)
    assert got.dtype == np.float16 and np.array_equal(got, eager.arrays[FEATURES_KEY][rows])
    assert np.array_equal(ds.frames(MASK_KEY, rows), eager.arrays[MASK_KEY][rows])
    # converted once: a second reader maps the cached files without decoding the parquet column
    again = LeRobotDataset(featured, keys=KEYS, mapped=KEYS)
    assert again.mapped[FEATURES_KEY].largest_batch_rows == 0
    assert np.array_equal(again.frames(FEATURES_KEY, rows), got)


def test_rewritten_features_get_a_fresh_cache_and_the_stale_one_goes(featured):
    LeRobotDataset(featured, keys=KEYS, mapped=KEYS)
    cache = mapped.cache_folder(featured)
    before = sorted(p.name for p in cache.glob("*.npy"))
    assert len(before) == 2 * len(KEYS)  # one per data file and key
    compute_features(featured, "image", {"channels": 4}, dim=16, batch_size=4, replace=True)
    ds = LeRobotDataset(featured, keys=KEYS, mapped=KEYS)
    after = sorted(p.name for p in cache.glob("*.npy"))
    assert len(after) == len(before) and not set(after) & set(before)
    assert np.array_equal(ds.frames(FEATURES_KEY, np.arange(len(ds))), LeRobotDataset(featured).arrays[FEATURES_KEY])


def test_cache_dir_can_live_outside_the_dataset(featured, tmp_path, monkeypatch):
    monkeypatch.setenv(mapped.CACHE_ENV, str(tmp_path / "cache"))
    ds = LeRobotDataset(featured, keys=KEYS, mapped=KEYS)
    assert not (featured / mapped.CACHE_DIR).exists()
    assert len(list((tmp_path / "cache").rglob("*.npy"))) == 2 * len(KEYS)
    assert ds.frames(FEATURES_KEY, [0]).shape == (1, 29, 16)


def test_non_finite_rows_are_refused_by_row(tmp_path):
    feats = {"observation.state": {"dtype": "float32", "shape": [2]},
             "observation.blob": {"dtype": "float32", "shape": [3, 2]}}
    with LeRobotWriter.create(tmp_path / "d", 10, "robosuite_panda", feats, check_finite=False) as w:
        for i in range(4):
            blob = np.full((3, 2), np.nan if i == 2 else 1.0, np.float32)
            w.add_frame({"observation.state": np.zeros(2, np.float32), "observation.blob": blob}, "t")
        w.save_episode()
    with pytest.raises(DatasetError, match=r"non-finite value \(NaN/inf\) in 'observation.blob' at dataset row 2"):
        LeRobotDataset(tmp_path / "d", keys=["observation.blob"], mapped=["observation.blob"])
    with pytest.raises(DatasetError, match="mapped feature 'observation.state' is not among the loaded keys"):
        LeRobotDataset(tmp_path / "d", keys=["observation.blob"], mapped=["observation.state"])


def test_training_batches_read_the_mapped_features_unnormalised(featured):
    """The recipe runner: the cached backbone's raw inputs come through the maps, equal to the stored
    rows, and get no statistics (they are the frozen VLM's own h_t, which the expert reads as is)."""
    from moss_core.data.order import batch_indices
    from moss_core.recipe import distributed
    from moss_core.recipe.runner import make_batch, prepare
    from moss_core.recipe.schema import load_recipe

    recipe = load_recipe("sim_gr00t_small", ['backbone="cached"', 'variant="base"', "modalities=[]", "batch_size=4"])
    prep = prepare(recipe, featured)
    assert FEATURES_KEY in prep.dataset.mapped and FEATURES_KEY not in prep.dataset.arrays
    assert not set(KEYS) & set(prep.normalizer.modes)  # no normalisation, so no stats needed
    eager = LeRobotDataset(featured)
    for step in (0, 3):
        batch = make_batch(prep, step, distributed.DistContext())
        idx = batch_indices(recipe.seed, step, len(eager), recipe.batch_size)
        assert torch.equal(batch[FEATURES_KEY], torch.from_numpy(eager.arrays[FEATURES_KEY][idx]))
        assert torch.equal(batch[MASK_KEY], torch.from_numpy(eager.arrays[MASK_KEY][idx]))


def test_camera_frames_are_mapped_zero_copy(featured, monkeypatch):
    key = "observation.images.agentview"
    monkeypatch.setattr(mapped.MappedImages, "default_batch_rows", lambda self: 4)
    LeRobotDataset(featured, keys=[key], mapped=[key])  # converts the PNG column once
    start = pa.total_allocated_bytes()
    eager = LeRobotDataset(featured, keys=[key])  # the old way: every PNG in arrow memory
    held = pa.total_allocated_bytes() - start
    start = pa.total_allocated_bytes()
    ds = LeRobotDataset(featured, keys=[key], mapped=[key])
    assert pa.total_allocated_bytes() - start < held // 10  # the mapped frames are the OS's pages
    assert key in ds.mapped and key not in ds._images
    col = ds.mapped[key]
    assert 0 < col.batch_rows == 4 and all(len(m) for m in col.maps)
    for i in (0, 7, 14):  # rows in both data files
        assert np.array_equal(ds.image(key, i), eager.image(key, i))
