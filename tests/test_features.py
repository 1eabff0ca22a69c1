"""`moss features`: a frozen backbone's h_t stored in a LeRobot dataset for the cached backbone
(fp16, streamed, resumable, committed by info.json, refusing another backbone's features)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from moss_core.backbones import CachedBackbone
from moss_core.cli.app import app
from moss_core.data import columns
from moss_core.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter
from moss_core.features import (
    FEATURES_KEY,
    MASK_KEY,
    backbone_stamp,
    build_backbone,
    compute_features,
    frame_batch,
)

FEATURES = {
    "observation.images.agentview": {"dtype": "image", "shape": [24, 32, 3], "names": None},
    "observation.state": {"dtype": "float32", "shape": [10], "names": None},
    "action": {"dtype": "float32", "shape": [7], "names": None},
}
TASKS = ["lift the cube", "wipe the board"]


def write_dataset(root, sessions=(2, 1), frames=5, seed=0):
    """Episodes written in several writer sessions, so the dataset spans several data files."""
    rng = np.random.default_rng(seed)
    episode = 0
    for s, n_episodes in enumerate(sessions):
        with LeRobotWriter.create(root, 20, "robosuite_panda", FEATURES, append=s > 0) as w:
            for _ in range(n_episodes):
                for _ in range(frames):
                    w.add_frame({"observation.images.agentview": rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                                 "observation.state": rng.normal(size=10).astype(np.float32),
                                 "action": rng.normal(size=7).astype(np.float32)}, TASKS[episode % 2])
                w.save_episode()
                episode += 1
    return root


def data_files(root):
    return columns.data_files(LeRobotDataset(root, keys=[]))


def expected_features(root, options, dim=16):
    """The backbone run directly over the stored frames (all at once), for comparison."""
    ds = LeRobotDataset(root)
    backbone = build_backbone("image", ds, options, dim)
    rows = [batch for f in data_files(root) for batch in pq.ParquetFile(f).iter_batches(batch_size=1000)]
    with torch.no_grad():
        outs = [backbone(frame_batch(b, ds, "cpu")) for b in rows]
    return torch.cat([h for h, _ in outs]).numpy(), torch.cat([m for _, m in outs]).numpy()


def test_features_equal_the_backbone_and_are_fp16(tmp_path):
    root = write_dataset(tmp_path / "d")
    before = LeRobotDataset(root)
    calls = []
    summary = compute_features(root, "image", {"channels": 8}, dim=16, batch_size=4,
                               progress=lambda done, total: calls.append((done, total)))
    assert summary["files"] == len(data_files(root)) == 2 and summary["frames"] == before.num_frames == 15
    assert calls[-1] == (15, 15) and all(b >= a for (a, _), (b, _) in itertools.pairwise(calls))
    info = json.loads((root / "meta/info.json").read_text())
    S = 1 + 12 + 16  # state token + task words + a 4x4 grid per camera
    assert info["features"][FEATURES_KEY] == {"dtype": "float16", "shape": [S, 16], "names": None}
    assert info["features"][MASK_KEY]["shape"] == [S] and info["features"][MASK_KEY]["dtype"] == "bool"
    assert info[columns.STAMPS][FEATURES_KEY]["backbone"] == "image"
    ds = LeRobotDataset(root)
    assert ds.arrays[FEATURES_KEY].dtype == np.float16 and ds.arrays[FEATURES_KEY].shape == (15, S, 16)
    h, mask = expected_features(root, {"channels": 8})
    np.testing.assert_allclose(ds.arrays[FEATURES_KEY].astype(np.float32), h, rtol=2e-3, atol=2e-3)
    assert np.array_equal(ds.arrays[MASK_KEY], mask) and not mask.all()  # task-word padding is masked
    # the recorded data is untouched, frame for frame
    for key in ("observation.state", "action"):
        assert np.array_equal(ds.arrays[key], before.arrays[key])
    assert np.array_equal(ds.image("observation.images.agentview", 7), before.image("observation.images.agentview", 7))
    # and the cached backbone takes them (fp16 in, fp32 out)
    tokens, valid = CachedBackbone(16, 9)({FEATURES_KEY: torch.from_numpy(ds.arrays[FEATURES_KEY][:2]),
                                           MASK_KEY: torch.from_numpy(ds.arrays[MASK_KEY][:2])})
    assert tokens.dtype == torch.float32 and valid.dtype == torch.bool


def test_batches_are_streamed_not_held(tmp_path):
    root = write_dataset(tmp_path / "d")
    sizes = []
    feats = {"x": {"dtype": "float16", "shape": [2], "names": None}}

    def compute(batch):
        sizes.append(batch.num_rows)
        return {"x": np.zeros((batch.num_rows, 2), np.float16)}

    columns.add_frame_columns(root, feats, {"backbone": "zeros"}, compute, [], batch_size=3)
    assert max(sizes) <= 3 and sum(sizes) == 15


def test_interrupted_run_commits_nothing_and_resumes(tmp_path):
    root = write_dataset(tmp_path / "d")
    feats = {"x": {"dtype": "float16", "shape": [2], "names": None}}
    stamp = {"backbone": "index"}
    first = data_files(root)[0]

    def compute(batch, fail_on=None):
        index = batch.column("index").to_numpy()
        if fail_on is not None and index.max() >= fail_on:
            raise RuntimeError("killed")
        return {"x": np.stack([index, -index], 1).astype(np.float16)}

    with pytest.raises(RuntimeError, match="killed"):
        columns.add_frame_columns(root, feats, stamp, lambda b: compute(b, fail_on=10), [], batch_size=4)
    assert "x" not in LeRobotDataset(root).features  # not committed; the dataset reads as before
    assert columns._file_stamps(first) == {"x": stamp}  # the finished file keeps its work
    assert not list(root.rglob("*.tmp"))
    mtime = first.stat().st_mtime_ns
    done = columns.add_frame_columns(root, feats, stamp, compute, [], batch_size=4)
    assert done == {"files": 1, "skipped": 1, "frames": 5} and first.stat().st_mtime_ns == mtime
    ds = LeRobotDataset(root)
    assert np.array_equal(ds.arrays["x"][:, 0], np.arange(15)) and np.array_equal(ds.arrays["x"][:, 1], -np.arange(15))


def test_another_backbone_is_refused_and_same_one_is_a_no_op(tmp_path):
    root = write_dataset(tmp_path / "d", sessions=(1,))
    compute_features(root, "image", {"channels": 8}, dim=16)
    info = (root / "meta/info.json").read_text()
    again = compute_features(root, "image", {"channels": 8}, dim=16)
    assert again["files"] == 0 and (root / "meta/info.json").read_text() == info
    with pytest.raises(DatasetError, match=r"holds features of backbone 'image' \(config .*\), not backbone 'image'"):
        compute_features(root, "image", {"channels": 4}, dim=16)  # another config: another hash
    with pytest.raises(DatasetError, match="recorded data, not derived features"):
        columns.add_frame_columns(root, {"action": FEATURES["action"]}, {"backbone": "x"}, lambda b: {}, [])
    swapped = compute_features(root, "image", {"channels": 4}, dim=16, replace=True)
    assert swapped["files"] == 1
    assert columns.committed_stamp(root, FEATURES_KEY)["config_hash"] == swapped["config_hash"] != again["config_hash"]


def test_stamp_hashes_weights_not_just_options(tmp_path):
    root = write_dataset(tmp_path / "d", sessions=(1,))
    ds = LeRobotDataset(root, keys=[])
    a = backbone_stamp("image", build_backbone("image", ds, {}, 16, seed=0), {})
    b = backbone_stamp("image", build_backbone("image", ds, {}, 16, seed=1), {})
    c = backbone_stamp("image", build_backbone("image", ds, {}, 16, seed=0), {})
    assert a["config_hash"] != b["config_hash"] and a == c


def test_cli_features_and_one_line_errors(tmp_path):
    root = write_dataset(tmp_path / "d", sessions=(1,))
    runner = CliRunner()
    ok = runner.invoke(app, ["features", "--backbone", "image", "--data", str(root), "--dim", "16",
                             "--set", "channels=8", "-q"])
    assert ok.exit_code == 0, ok.output
    assert "observation.vlm_features [29, 16] fp16 from 'image'" in ok.output
    other = runner.invoke(app, ["features", "-b", "image", "-d", str(root), "--dim", "16", "--set", "channels=4", "-q"])
    assert other.exit_code == 2 and other.output.strip().startswith("error:") and "pass replace" in other.output
    assert len(other.output.strip().splitlines()) == 1
    no_dim = runner.invoke(app, ["features", "-b", "image", "-d", str(root), "-q"])
    assert no_dim.exit_code == 2 and "needs --dim" in no_dim.output
    unknown = runner.invoke(app, ["features", "-b", "nope", "-d", str(root), "--dim", "4", "-q"])
    assert unknown.exit_code == 2 and "nope" in unknown.output


def test_a_second_writer_is_refused_while_features_run(tmp_path):
    root = write_dataset(tmp_path / "d", sessions=(1,))
    feats = {"x": {"dtype": "float16", "shape": [1], "names": None}}
    with columns.writer_lock(root), pytest.raises(DatasetError, match="being written by another process"):
        columns.add_frame_columns(root, feats, {"backbone": "zeros"}, lambda b: {"x": np.zeros(b.num_rows)}, [])
    columns.add_frame_columns(root, feats, {"backbone": "zeros"}, lambda b: {"x": np.zeros(b.num_rows)}, [])
    assert "x" in LeRobotDataset(root).features
