"""How much does a SoftGrasp policy's grip command depend on its tactile stream once the pads touch?

Two copies of one checkpoint see the same observations, one of them with tactile dead
(``predict_action(obs, dead=("tactile",))``), and start every episode from the same sampling
noise; the env follows the first.  At every re-plan after the first touch (tactile > 1 N) the
chunks' gripper channel is compared: mean |grip(live) - grip(dead)| over the chunk, and how
many re-plans differ by more than FLIP (another command).  Large cups
only (a touch comes early and decides HOLD), env seeds 300000+.

    python docs/results/softgrasp_diagnosis/stream_effect.py RUN/runs/moss_tactile_s0/final [...]"""

import sys

import numpy as np
import torch

from moss_core.policy import MossPolicy
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.execution import ChunkExecutor

EPISODES = 8  # large cups
TOUCH_N = 1.0
FLIP = 0.5  # mean gap over a chunk that means another command, not a nudge

torch.set_num_threads(1)
env = MossSimEnv("SoftGrasp")
for checkpoint in sys.argv[1:]:
    live, dead = MossPolicy.from_checkpoint(checkpoint), MossPolicy.from_checkpoint(checkpoint)
    gaps, seed, done = [], 300000, 0
    while done < EPISODES:
        obs, info = env.reset(seed=seed)
        if not env.task.hidden["large"]:
            seed += 1
            continue
        live.reset(seed=seed)
        dead.reset(seed=seed)
        executor, touched = ChunkExecutor(8), False
        for _ in range(env.horizon):
            frame = {**obs, "task": env.instruction}
            touched = touched or float(np.abs(obs["observation.tactile"]).sum()) > TOUCH_N
            if executor.needs_plan():
                a = live.predict_action(frame).actions
                b = dead.predict_action(frame, dead=("tactile",)).actions
                if touched:
                    gaps.append(float(np.abs(a[:8, 6] - b[:8, 6]).mean()))
                executor.add_chunk(a)
            else:
                live.build_batch(frame)  # the frames between re-plans enter both past windows
                dead.build_batch(frame, dead=("tactile",))
            obs, _, terminated, truncated, info = env.step(executor.next_action())
            if terminated or truncated:
                break
        seed, done = seed + 1, done + 1
    gaps = np.array(gaps)
    print(f"{checkpoint}: {len(gaps)} re-plans after a touch; mean |grip(live) - grip(tactile dead)| "
          f"{gaps.mean():.3f} (the command spans -1..1); {int((gaps > FLIP).sum())} re-plans differ by more "
          f"than {FLIP} (a different decision: close on or hold)")
