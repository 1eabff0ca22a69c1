"""The decisive run's dataset with FragileGrasp's statistics for two channels: the offset along the
pads (environment state 8, as docs/results/three_norm/prepare.py) and the gripper opening (state 6,
whose pooled spread is twice FragileGrasp's).  Written and committed with
recipes/sim_three_grip.toml, before either ran (docs/simulation.md, round 9).

    python docs/results/three_grip/prepare.py SRC DST

Copies the LeRobot dataset SRC to DST, sets those channels' mean and std in DST/meta/stats.json to
SRC's FragileGrasp frames', commits the new stats.json in meta/info.json (its sha256) and checks that
the dataset reads them.  Frames and every other statistic are unchanged."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from moss_core.data.lerobot import LeRobotDataset, commit_stats

CHANNELS = (("observation.environment_state", 8), ("observation.state", 6))
INSTRUCTION = "pick up the egg gently and place it on the dish"  # FragileGrasp's

src, dst = Path(sys.argv[1]), Path(sys.argv[2])
if dst.exists():
    sys.exit(f"{dst} exists; refusing to overwrite it")
ds = LeRobotDataset(src)
rows = np.concatenate([np.arange(int(ep["dataset_from_index"]), int(ep["dataset_to_index"])) for ep in ds.episodes
                       if INSTRUCTION in str(ep.get("tasks"))])
shutil.copytree(src, dst)
stats_path = dst / "meta" / "stats.json"
stats = json.loads(stats_path.read_text())
wanted = {}
for key, ch in CHANNELS:
    values = ds.arrays[key][rows, ch]
    entry = stats[key]
    before = (entry["mean"][ch], entry["std"][ch])
    entry["mean"][ch], entry["std"][ch] = float(values.mean()), float(values.std())
    wanted[key, ch] = float(values.std())
    print(f"{key} channel {ch}: mean/std {before[0]:.4f}/{before[1]:.4f} -> {entry['mean'][ch]:.4f}/{entry['std'][ch]:.4f} "
          f"({len(rows)} FragileGrasp frames)")
commit_stats(dst, stats)
loaded = LeRobotDataset(dst).stats
for (key, ch), std in wanted.items():
    if abs(loaded[key]["std"][ch] - std) > 1e-9:
        sys.exit(f"{dst}: the dataset still reads {key} channel {ch}'s std as {loaded[key]['std'][ch]}")
