"""Does a SoftGrasp checkpoint use its tactile stream?  Told offline, from its training data, no simulation.

On the demonstrations' large-cup episodes, the 16 frames from the first touch on (a pad's summed
|reading| > 1 N; the privileged expert holds there), the checkpoint samples its chunk twice from the
same flow noise: with tactile live and with tactile dead (the stream masked, as `moss eval --dead`).
The measure is the mean |grip(live) - grip(dead)| over the first 8 actions of each chunk (the command
spans -1..1): what the stream changes in the decision that SoftGrasp's large cups turn on.

    python docs/results/stream_use/offline.py DATA CHECKPOINT [CHECKPOINT ...]

Written and committed before it ran on any checkpoint (docs/simulation.md, round 7), with its rule:
the threshold is the midpoint between the largest value of a checkpoint that ignores its stream and
the smallest of one that uses it (holds at least 26 of the 52 large cups at 8 actions per chunk on
seeds 300000+), over the twelve checkpoints of sim_softgrasp_act1 (calibration: 8 use, 4 ignore);
it is then applied, unchanged, to the eight of sim_softgrasp_swap and the fourteen new of
sim_softgrasp_init (test), and its agreement with the simulation reported, whatever it is."""

import json
import sys

import numpy as np
import torch

from moss_core.data.lerobot import LeRobotDataset
from moss_core.data.windows import WindowedDataset
from moss_core.policy import MossPolicy

TOUCH_N = 1.0
WINDOW = 16  # frames from the first touch
EXECUTED = 8  # actions per chunk the evaluation executes

torch.set_num_threads(2)
ds = LeRobotDataset(sys.argv[1])
tactile = ds.arrays["observation.tactile"]
rows = []
for ep in ds.episodes:
    if not json.loads(ep["hidden"])["large"]:
        continue
    lo, hi = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
    touched = np.flatnonzero(np.abs(tactile[lo:hi]).sum(1) > TOUCH_N)
    if len(touched):
        rows.extend(range(lo + touched[0], min(hi, lo + touched[0] + WINDOW)))
rows = np.array(rows)
for checkpoint in sys.argv[2:]:
    policy = MossPolicy.from_checkpoint(checkpoint)
    windows = WindowedDataset(ds, horizon=policy.horizon, modalities=policy.modalities, use_env=True)
    gaps = []
    for start in range(0, len(rows), 64):
        batch = policy.normalizer(windows.batch(rows[start:start + 64]))
        dead = dict(batch)
        dead["observation.tactile.present"] = torch.zeros(len(batch["action"]), dtype=torch.bool)
        grip = []
        for b in (batch, dead):
            sample = policy.model.sample(b, generator=torch.Generator().manual_seed(start))
            grip.append(policy.normalizer.unnormalize_key("action", sample.actions)[:, :EXECUTED, 6])
        gaps.append((grip[0] - grip[1]).abs().mean(dim=1))
    gaps = torch.cat(gaps)
    print(f"{checkpoint}: {len(rows)} frames after a large cup's touch; mean |grip(live) - grip(tactile dead)| "
          f"{gaps.mean():.4f}", flush=True)
