"""A task-agnostic stream-use score: does it rank the checkpoints that use their stream above those that ignore it?

offline.py's score knows SoftGrasp: the large cups' frames after the touch, the grip channel.  This one
knows nothing of the task: on 1024 frames drawn at random (seed 0) from the training data, the checkpoint
samples its chunk twice from the same flow noise, with the stream live and with it dead (masked, as
`moss eval --dead`), and the score is the mean |a(live) - a(dead)| over the 8 executed actions and every
action channel, in the normalised action units the model is trained in (so no channel's range dominates).

    python docs/results/stream_use/generic.py DATA MODALITY CHECKPOINT [CHECKPOINT ...]

Written and committed before it ran on any checkpoint (docs/simulation.md, round 8).  It runs on the 34
SoftGrasp checkpoints whose use of the stream the simulation decided in round 7 (calibration.txt,
test.txt: a checkpoint uses its stream when it holds at least 26 of the 52 large cups at 8 actions per
chunk on seeds 300000+; 16 use it, 18 ignore it).  Fixed before the run, all reported:
  - the AUC of the score, users against ignorers, over the 34;
  - offline.py's rule: the midpoint threshold calibrated on sim_softgrasp_act1's 12, applied unchanged to
    the other 22, and its agreement with the simulation;
  - seed selection without a threshold: over the ten paper-faithful seeds (sim_softgrasp_act1's s0-5 and
    sim_softgrasp_init's s6-9), for every pair of seeds, does the higher-scoring one use its stream
    whenever either does?
"""

import sys

import numpy as np
import torch

from moss_core.data.lerobot import LeRobotDataset
from moss_core.data.windows import WindowedDataset
from moss_core.policy import MossPolicy

FRAMES = 1024
EXECUTED = 8  # actions per chunk the evaluation executes


def score(policy: MossPolicy, windows: WindowedDataset, rows: np.ndarray, modality: str) -> float:
    """Mean |a(live) - a(dead)| over rows x executed actions x channels, normalised action units."""
    gaps = []
    for start in range(0, len(rows), 64):
        batch = policy.normalizer(windows.batch(rows[start:start + 64]))
        dead = dict(batch)
        dead[f"observation.{modality}.present"] = torch.zeros(len(batch["action"]), dtype=torch.bool)
        live, gone = (policy.model.sample(b, generator=torch.Generator().manual_seed(start)).actions[:, :EXECUTED]
                      for b in (batch, dead))
        gaps.append((live - gone).abs().mean(dim=(1, 2)))
    return float(torch.cat(gaps).mean())


def main(argv: list[str]) -> None:
    data, modality, *checkpoints = argv
    torch.set_num_threads(2)
    ds = LeRobotDataset(data)
    rows = np.sort(np.random.default_rng(0).choice(len(ds), size=min(FRAMES, len(ds)), replace=False))
    for checkpoint in checkpoints:
        policy = MossPolicy.from_checkpoint(checkpoint)
        windows = WindowedDataset(ds, horizon=policy.horizon, modalities=policy.modalities, use_env=True)
        print(f"{checkpoint}: {len(rows)} random frames; mean |a(live) - a({modality} dead)| "
              f"{score(policy, windows, rows, modality):.4f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
