"""The dataset writer under kills and a second writer; the reader against malformed datasets.

The fault-injection test makes the k-th rename of an append fail (for every k: every commit
point of the writer), treats the writer as killed there, and checks that the dataset loads
exactly the previously committed episodes, frames and stats, and that the next append works.
"""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import moss_core.io as mio
from moss_core.data.lerobot import DatasetError, LeRobotDataset, LeRobotWriter, StatsIgnoredWarning, commit_stats

FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3], "names": None},
    "action": {"dtype": "float32", "shape": [2], "names": None},
    "observation.images.cam": {"dtype": "image", "shape": [4, 4, 3], "names": None},
}


def write(root, lengths, seed, append=True, task="push"):
    rng = np.random.default_rng(seed)
    w = LeRobotWriter.create(root, fps=10, robot_type="sim", features=FEATURES, append=append)
    for e, n in enumerate(lengths):
        for _ in range(n):
            w.add_frame({"observation.state": rng.normal(size=3), "action": rng.normal(size=2),
                         "observation.images.cam": rng.integers(0, 255, (4, 4, 3), dtype=np.uint8)},
                        task=f"{task} {seed}")
        w.save_episode(meta={"seed": seed})
    return w


def snapshot(root):
    ds = LeRobotDataset(root)
    return ds, {k: v.copy() for k, v in ds.arrays.items()}


def assert_same(root, ref):
    ds, arrays = snapshot(root)
    ref_ds, ref_arrays = ref
    assert len(ds.episodes) == len(ref_ds.episodes) and ds.num_frames == ref_ds.num_frames
    assert ds.episodes == ref_ds.episodes
    assert all(np.array_equal(arrays[k], ref_arrays[k]) for k in ref_arrays)
    assert ds.image("observation.images.cam", ds.num_frames - 1).shape == (4, 4, 3)
    assert set(ds.stats) == set(ref_ds.stats)
    for k, st in ref_ds.stats.items():
        for name in ("mean", "std", "min", "max", "count"):
            np.testing.assert_allclose(np.asarray(ds.stats[k][name]), np.asarray(st[name]), rtol=1e-9, atol=1e-12)


class Killed(BaseException):
    """The process dies here (not an Exception: nothing may catch it)."""


def count_replaces(root, monkeypatch):
    calls = []
    real = os.replace
    monkeypatch.setattr(mio.os, "replace", lambda a, b: (calls.append(b), real(a, b))[1])
    write(root, [3, 2], seed=9).close()
    monkeypatch.setattr(mio.os, "replace", real)
    return len(calls)


def test_a_kill_at_every_commit_point_keeps_the_committed_dataset(tmp_path, monkeypatch):
    probe = tmp_path / "probe"
    write(probe, [2, 2], seed=1, append=False).close()
    n_points = count_replaces(probe, monkeypatch)
    assert n_points >= 5  # data file, episodes, tasks, stats, info
    real = os.replace
    stats_ahead = []
    for k in range(n_points):
        root = tmp_path / f"kill-{k}"
        write(root, [2, 2], seed=1, append=False).close()
        ref = snapshot(root)
        committed_stats = (root / "meta/stats.json").read_bytes()
        calls = [0]

        def replace(a, b, k=k, calls=calls):
            if calls[0] == k:
                raise Killed(f"killed before rename {k} ({b})")
            calls[0] += 1
            return real(a, b)

        monkeypatch.setattr(mio.os, "replace", replace)
        w = write(root, [3, 2], seed=2)
        with pytest.raises(Killed):
            w.close()
        monkeypatch.setattr(mio.os, "replace", real)
        w.release()  # the OS drops the dead process's lock
        ahead = (root / "meta/stats.json").read_bytes() != committed_stats
        stats_ahead.append(ahead)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            assert_same(root, ref)  # exactly the previously committed episodes, frames and stats
            write(root, [1], seed=3).close()  # the next append works and sees only committed data
        # a kill between the stats.json and info.json renames, and only there, says the stats were rebuilt
        assert len([w for w in seen if w.category is StatsIgnoredWarning]) == (2 if ahead else 0), k
        ds = LeRobotDataset(root)
        assert len(ds.episodes) == len(ref[0].episodes) + 1 and ds.num_frames == ref[0].num_frames + 1
        assert [e["episode_index"] for e in ds.episodes] == list(range(len(ds.episodes)))
        np.testing.assert_allclose(ds.stats["action"]["count"], [ds.num_frames])
        assert not [p for p in root.rglob(".*.tmp")]
    assert sum(stats_ahead) == 1  # one kill point lies between the two renames


def test_a_second_writer_is_refused_and_the_first_commits(tmp_path):
    write(tmp_path, [2], seed=0, append=False).close()
    first = write(tmp_path, [2], seed=1)
    with pytest.raises(DatasetError, match="being written by another process"):
        write(tmp_path, [2], seed=2)
    assert len(LeRobotDataset(tmp_path).episodes) == 1  # a reader never counts the open session
    first.close()
    assert len(LeRobotDataset(tmp_path).episodes) == 2
    write(tmp_path, [1], seed=3).close()  # the lock went with close()
    assert len(LeRobotDataset(tmp_path).episodes) == 3


def test_temp_names_are_unique_per_writer(tmp_path):
    a, b = mio.temp_name(tmp_path / "file-000.parquet"), mio.temp_name(tmp_path / "file-000.parquet")
    assert a != b and str(os.getpid()) in a.name


def _rewrite(path, fn):
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


def test_rows_of_the_wrong_length_are_refused(tmp_path):
    write(tmp_path, [2], seed=0, append=False).close()
    path = next(tmp_path.glob("data/chunk-*/file-*.parquet"))

    def ragged(t):
        col = pa.array([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0]], pa.list_(pa.float32()))  # 4 + 2 values, 3 declared
        return t.set_column(t.schema.get_field_index("observation.state"), "observation.state", col)

    _rewrite(path, ragged)
    with pytest.raises(DatasetError, match=r"'observation.state': row 0 holds 4 values"):
        LeRobotDataset(tmp_path)


def test_episode_boundaries_that_disagree_with_episode_index_are_refused(tmp_path):
    write(tmp_path, [3, 3], seed=0, append=False).close()
    ep = next(tmp_path.glob("meta/episodes/chunk-*/file-*.parquet"))

    def shift(t):
        i = t.schema.get_field_index("dataset_to_index")
        j = t.schema.get_field_index("dataset_from_index")
        t = t.set_column(i, "dataset_to_index", pa.array([4, 6], pa.int64()))
        return t.set_column(j, "dataset_from_index", pa.array([0, 4], pa.int64()))

    _rewrite(ep, shift)
    with pytest.raises(DatasetError, match="episode"):
        LeRobotDataset(tmp_path)


def test_corrupt_parquet_and_stats_name_the_file(tmp_path):
    write(tmp_path, [2], seed=0, append=False).close()
    path = next(tmp_path.glob("data/chunk-*/file-*.parquet"))
    raw = bytearray(path.read_bytes())
    raw[8:200] = b"\x00" * 192
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"data/chunk-000/file-000\.parquet"):
        LeRobotDataset(tmp_path)


def test_stats_ahead_of_info_are_not_trusted(tmp_path):
    """A kill between the stats.json and info.json renames: the reader uses the committed stats."""
    write(tmp_path, [3], seed=0, append=False).close()
    ref = snapshot(tmp_path)
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    stats["action"]["mean"] = [1e6, 1e6]
    (tmp_path / "meta/stats.json").write_text(json.dumps(stats))
    with pytest.warns(StatsIgnoredWarning, match=r"meta/stats.json is not the one meta/info.json committed") as seen:
        assert_same(tmp_path, ref)
    assert "moss_stats_sha256" in str(seen[0].message) and "appending" not in str(seen[0].message)
    # the writer says the same, and that its next commit overwrites the file
    with pytest.warns(StatsIgnoredWarning, match="appending will overwrite it"):
        LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=FEATURES, append=True).close()


def test_a_committed_stats_json_reads_without_a_warning(tmp_path):
    """The writer's stats, and hand-set ones committed with commit_stats, are read as written;
    commit_stats waits its turn behind an open writer."""
    write(tmp_path, [2], seed=0, append=False).close()
    with warnings.catch_warnings():
        warnings.simplefilter("error", StatsIgnoredWarning)
        stats = LeRobotDataset(tmp_path).stats
        stats["action"]["mean"] = [1e6, 1e6]
        commit_stats(tmp_path, stats)
        assert LeRobotDataset(tmp_path).stats["action"]["mean"] == [1e6, 1e6]
    writer = write(tmp_path, [1], seed=1)
    with pytest.raises(DatasetError, match="being written by another process"):
        commit_stats(tmp_path, stats)
    writer.close()
    with pytest.raises(DatasetError, match="info.json"):
        commit_stats(tmp_path / "nothing", stats)
    assert not (tmp_path / "nothing").exists()


def test_a_full_disk_while_writing_names_the_file_and_keeps_the_dataset(tmp_path, monkeypatch):
    write(tmp_path, [2], seed=0, append=False).close()
    ref = snapshot(tmp_path)

    def full(self, table, *a, **k):
        raise OSError("IOError: No space left on device")  # pyarrow's message, no errno or file

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full)
    w = LeRobotWriter.create(tmp_path, fps=10, robot_type="sim", features=FEATURES, append=True)
    with pytest.raises(DatasetError, match=r"cannot write .*data/chunk-000/file-001\.parquet: .*No space left"):
        with w:
            w.add_frame({"observation.state": np.zeros(3), "action": np.zeros(2),
                         "observation.images.cam": np.zeros((4, 4, 3), np.uint8)}, task="t")
            w.save_episode()
    monkeypatch.undo()
    assert_same(tmp_path, ref)
    write(tmp_path, [1], seed=2).close()  # lock released, temp removed
    assert not list(tmp_path.rglob(".*.tmp"))
