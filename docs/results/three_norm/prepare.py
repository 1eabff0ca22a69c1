"""The decisive run's dataset with FragileGrasp's statistics for one channel: a test of round 8's
hypothesis that pooled normalisation hides the grasp's offset along the pads (docs/simulation.md).

    python docs/results/three_norm/prepare.py SRC DST

Copies the LeRobot dataset SRC to DST and, in DST/meta/stats.json (which Normalizer.from_dataset
reads), replaces observation.environment_state channel 8 (eef minus object, y: the pads' axis on
FragileGrasp) mean and std by those of SRC's FragileGrasp frames.  Nothing else changes: the frames,
every other channel's and key's statistics.  Written and committed with recipes/sim_three_norm.toml,
before either ran.  Its first version wrote stats.json without committing it in info.json, so the
dataset ignored it and that run trained with the pooled statistics (docs/simulation.md reports it);
it now commits the digest and checks that the dataset reads the new statistics."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from moss_core.data.lerobot import LeRobotDataset, commit_stats

CHANNEL = 8
INSTRUCTION = "pick up the egg gently and place it on the dish"  # FragileGrasp's

src, dst = Path(sys.argv[1]), Path(sys.argv[2])
if dst.exists():
    sys.exit(f"{dst} exists; refusing to overwrite it")
ds = LeRobotDataset(src)
env = ds.arrays["observation.environment_state"]
rows = [np.arange(int(ep["dataset_from_index"]), int(ep["dataset_to_index"])) for ep in ds.episodes
        if INSTRUCTION in str(ep.get("tasks"))]
values = env[np.concatenate(rows), CHANNEL]
shutil.copytree(src, dst)
stats_path = dst / "meta" / "stats.json"
stats = json.loads(stats_path.read_text())
entry = stats["observation.environment_state"]
before = (entry["mean"][CHANNEL], entry["std"][CHANNEL])
entry["mean"][CHANNEL], entry["std"][CHANNEL] = float(values.mean()), float(values.std())
# info.json commits the stats by digest; a stats.json it did not commit is ignored and rebuilt from the
# episodes' own (pooled) stats, which is what this script's first version ran into
commit_stats(dst, stats)
loaded = LeRobotDataset(dst).stats["observation.environment_state"]["std"][CHANNEL]
if abs(loaded - values.std()) > 1e-9:
    sys.exit(f"{dst}: the dataset still reads channel {CHANNEL}'s std as {loaded}")
print(f"{len(rows)} FragileGrasp episodes, {len(values)} frames: channel {CHANNEL} mean/std "
      f"{before[0]:.4f}/{before[1]:.4f} -> {entry['mean'][CHANNEL]:.4f}/{entry['std'][CHANNEL]:.4f}")
