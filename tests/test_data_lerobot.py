"""LeRobot v3.0 writer/reader: round trip, layout, append rules, atomic commit, bad input."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from moss_core.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
    "action": {"dtype": "float32", "shape": [2], "names": None},
    "observation.torque": {"dtype": "float32", "shape": [4], "names": None},
    "observation.images.cam": {"dtype": "image", "shape": [6, 5, 3], "names": ["height", "width", "channel"]},
}


def frame(rng, t):
    return {
        "observation.state": rng.normal(size=3),
        "action": rng.normal(size=2),
        "observation.torque": np.full(4, float(t)),
        "observation.images.cam": rng.integers(0, 255, size=(6, 5, 3), dtype=np.uint8),
    }


def write(root, lengths, seed=0, append=False, task="push"):
    rng = np.random.default_rng(seed)
    frames = []
    w = LeRobotWriter.create(root, fps=10, robot_type="sim", features=FEATURES, append=append)
    for e, n in enumerate(lengths):
        for t in range(n):
            f = frame(rng, t)
            frames.append(f)
            w.add_frame(f, task=f"{task} {e % 2}")
        w.save_episode(meta={"success": e % 2 == 0, "hidden": {"mass": 0.5 + e}})
    w.close()
    return frames


def test_round_trip_values_layout_and_stats(tmp_path):
    frames = write(tmp_path, [4, 7, 3])
    ds = LeRobotDataset(tmp_path)
    assert ds.num_frames == 14 and len(ds.episodes) == 3
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 14 and info["total_tasks"] == 2
    assert info["features"]["observation.state"]["names"] == ["x", "y", "z"]
    data = pq.read_table(tmp_path / "data/chunk-000/file-000.parquet")
    for col in ("index", "episode_index", "frame_index", "timestamp", "task_index"):
        assert col in data.column_names
    np.testing.assert_array_equal(data.column("index").to_numpy(), np.arange(14))
    np.testing.assert_allclose(data.column("timestamp").to_numpy()[4:6], [0.0, 0.1], atol=1e-6)
    np.testing.assert_array_equal(ds.episode_bounds(), [[0, 4], [4, 11], [11, 14]])
    state = np.stack([f["observation.state"] for f in frames]).astype(np.float32)
    np.testing.assert_array_equal(ds.arrays["observation.state"], state)
    np.testing.assert_array_equal(ds.image("observation.images.cam", 9), frames[9]["observation.images.cam"])
    assert ds.task(5) == "push 1" and ds.tasks == ["push 0", "push 1"]
    assert json.loads(ds.episodes[2]["hidden"]) == {"mass": 2.5} and ds.episodes[1]["success"] is False
    st = ds.stats["observation.state"]
    np.testing.assert_allclose(st["mean"], state.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["std"], state.std(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(st["min"], state.min(0))
    assert st["count"] == [14]


def test_append_adds_files_and_merges_stats(tmp_path):
    a = write(tmp_path, [5, 2], seed=1)
    b = write(tmp_path, [6], seed=2, append=True)
    ds = LeRobotDataset(tmp_path)
    assert [e["episode_index"] for e in ds.episodes] == [0, 1, 2]
    assert ds.episodes[2]["data/file_index"] == 1
    np.testing.assert_array_equal(ds.episode_index, [0] * 5 + [1] * 2 + [2] * 6)
    torque = np.stack([f["observation.torque"] for f in a + b])
    np.testing.assert_allclose(ds.stats["observation.torque"]["mean"], torque.mean(0), rtol=1e-6)
    np.testing.assert_allclose(ds.stats["observation.torque"]["std"], torque.std(0), rtol=1e-6)


def test_existing_dataset_needs_append_and_same_schema(tmp_path):
    write(tmp_path, [3])
    with pytest.raises(DatasetError, match="append=True"):
        LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=FEATURES)
    other = dict(FEATURES, action={"dtype": "float32", "shape": [3]})
    with pytest.raises(DatasetError, match="'action'"):
        LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=other, append=True)


def test_interrupted_write_leaves_committed_dataset_intact(tmp_path):
    write(tmp_path, [4, 4])
    before = (tmp_path / "meta/info.json").read_bytes()
    rng = np.random.default_rng(3)
    w = LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=FEATURES, append=True)
    w.add_frame(frame(rng, 0), task="x")
    w.save_episode()
    w._pq.close()  # the process dies here: no close(), no info.json update
    w._lock.release()  # ... and the OS drops its writer lock
    assert (tmp_path / "meta/info.json").read_bytes() == before
    ds = LeRobotDataset(tmp_path)
    assert ds.num_frames == 8 and len(ds.episodes) == 2
    write(tmp_path, [2], append=True)  # a later session still appends cleanly
    assert LeRobotDataset(tmp_path).num_frames == 10


def test_bad_frames_name_key_episode_and_frame(tmp_path):
    rng = np.random.default_rng(0)
    w = LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=FEATURES)
    f = frame(rng, 0)
    w.add_frame(f, task="t")
    bad = dict(f, **{"observation.torque": np.array([0.0, np.nan, 0.0, 0.0])})
    with pytest.raises(DatasetError, match=r"'observation.torque', episode 0, frame 1"):
        w.add_frame(bad, task="t")
    with pytest.raises(DatasetError, match=r"'action'.*shape \[3\], declared \[2\]"):
        w.add_frame(dict(f, action=np.zeros(3)), task="t")
    with pytest.raises(DatasetError, match="missing keys"):
        w.add_frame({"action": np.zeros(2)}, task="t")


def test_reader_errors(tmp_path):
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        LeRobotDataset(tmp_path)
    write(tmp_path, [3])
    with pytest.raises(DatasetError, match="observation.tactile.*its features"):
        LeRobotDataset(tmp_path, keys=["observation.tactile"])


def test_reads_a_dataset_laid_out_by_lerobot_itself(tmp_path):
    """As LeRobot + HF datasets write it: variable-length list columns, tasks indexed by the task
    string (pandas index column), image structs, 2 files referenced by the episodes table."""
    import io

    import pyarrow as pa
    from PIL import Image

    feats = {"observation.state": {"dtype": "float32", "shape": [2], "names": {"motors": ["a", "b"]}},
             "action": {"dtype": "float32", "shape": [2], "names": None},
             "observation.tactile": {"dtype": "float32", "shape": [3], "names": None},
             "observation.images.top": {"dtype": "image", "shape": [4, 4, 3], "names": ["height", "width", "channel"]},
             "timestamp": {"dtype": "float32", "shape": [1], "names": None},
             "frame_index": {"dtype": "int64", "shape": [1], "names": None},
             "episode_index": {"dtype": "int64", "shape": [1], "names": None},
             "index": {"dtype": "int64", "shape": [1], "names": None},
             "task_index": {"dtype": "int64", "shape": [1], "names": None}}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": 2, "total_frames": 5, "total_tasks": 1,
            "chunks_size": 1000, "fps": 30, "splits": {"train": "0:2"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "features": feats}
    (tmp_path / "meta/episodes/chunk-000").mkdir(parents=True)
    (tmp_path / "data/chunk-000").mkdir(parents=True)
    (tmp_path / "meta/info.json").write_text(json.dumps(info))

    def png(v):
        buf = io.BytesIO()
        Image.fromarray(np.full((4, 4, 3), v, np.uint8)).save(buf, format="PNG")
        return buf.getvalue()

    for file, (ep, n, start) in enumerate([(0, 3, 0), (1, 2, 3)]):
        rows = range(start, start + n)
        pq.write_table(pa.table({
            "observation.state": pa.array([[float(i), -float(i)] for i in rows], pa.list_(pa.float32())),
            "action": pa.array([[0.0, 1.0]] * n, pa.list_(pa.float32())),
            "observation.tactile": pa.array([[float(i)] * 3 for i in rows], pa.list_(pa.float32())),
            "observation.images.top": pa.array([{"bytes": png(10 * i), "path": f"frame_{i}.png"} for i in rows]),
            "timestamp": pa.array([i / 30 for i in range(n)], pa.float32()),
            "frame_index": pa.array(list(range(n)), pa.int64()),
            "episode_index": pa.array([ep] * n, pa.int64()),
            "index": pa.array(list(rows), pa.int64()),
            "task_index": pa.array([0] * n, pa.int64()),
        }), tmp_path / f"data/chunk-000/file-{file:03d}.parquet")
    pq.write_table(pa.table({"episode_index": [0, 1], "tasks": [["grasp"], ["grasp"]], "length": [3, 2],
                             "data/chunk_index": [0, 0], "data/file_index": [0, 1],
                             "dataset_from_index": [0, 3], "dataset_to_index": [3, 5]}),
                   tmp_path / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0], "__index_level_0__": ["grasp"]}), tmp_path / "meta/tasks.parquet")
    ds = LeRobotDataset(tmp_path)
    np.testing.assert_array_equal(ds.arrays["observation.state"][:, 0], np.arange(5))
    np.testing.assert_array_equal(ds.episode_bounds(), [[0, 3], [3, 5]])
    assert ds.task(4) == "grasp" and ds.image("observation.images.top", 4)[0, 0, 0] == 40
