"""Per task, each normalised key's spread against the pooled one: which of the three-task base's
normalisers would per-task statistics change, and by how much (docs/simulation.md, round 9).

    python docs/results/two_tasks/task_spread.py DATASET

Prints, per key and channel, the pooled std and each task's std / pooled std.  A ratio well under 1
is a channel the pooled statistics flatten for that task (FragileGrasp's channel 8 of the
environment state, 0.12, is what sim_three_norm.toml re-normalised); near 1 changes nothing."""

import sys

import numpy as np

from moss_core.data.lerobot import LeRobotDataset

KEYS = ("observation.state", "observation.environment_state", "action")

ds = LeRobotDataset(sys.argv[1], keys=list(KEYS))
short = [t.split()[0] + " " + " ".join(t.split()[1:4]) for t in ds.tasks]
for key in KEYS:
    x = ds.arrays[key].reshape(len(ds), -1).astype(np.float64)
    pooled = x.std(0)
    print(f"\n{key}: {x.shape[1]} channels, {len(x)} frames")
    print(f"  {'pooled std':34s}" + "".join(f"{s:8.4f}" for s in pooled))
    for i, name in enumerate(short):
        rows = x[ds.task_index == i]
        print(f"  {name[:26] + f' ({len(rows)})':34s}" + "".join(f"{r:8.3f}" for r in rows.std(0) / np.maximum(pooled, 1e-12)))
