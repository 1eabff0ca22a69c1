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
from moss_plugins.sim.evaluate import run_episode

EPISODES = 8  # large cups
TOUCH_N = 1.0
FLIP = 0.5  # mean gap over a chunk that means another command, not a nudge

torch.set_num_threads(1)
env = MossSimEnv("SoftGrasp")
large = []  # the first EPISODES env seeds from 300000 with a large cup
seed = 300000
while len(large) < EPISODES:
    if env.reset(seed=seed)[1]["hidden"]["large"]:
        large.append(seed)
    seed += 1

for checkpoint in sys.argv[1:]:
    live, dead = MossPolicy.from_checkpoint(checkpoint), MossPolicy.from_checkpoint(checkpoint)
    gaps = []
    for seed in large:
        touched = [False]  # a pad has felt the cup in this episode

        def twin(step, obs, prediction, seed=seed, touched=touched):
            """run_episode drives ``live``; the tactile-dead twin sees the same frames."""
            if step == 0:
                dead.reset(seed=seed)  # the same sampling noise as live's (run_episode resets it)
            frame = {**obs, "task": env.instruction}
            touched[0] = touched[0] or float(np.abs(obs["observation.tactile"]).sum()) > TOUCH_N
            if prediction is None:
                dead.build_batch(frame, dead=("tactile",))  # a frame between re-plans enters its window
                return
            b = dead.predict_action(frame, dead=("tactile",)).actions
            if touched[0]:
                gaps.append(float(np.abs(prediction.actions[:8, 6] - b[:8, 6]).mean()))

        run_episode(env, live, seed, 8, on_step=twin)
    gaps = np.array(gaps)
    print(f"{checkpoint}: {len(gaps)} re-plans after a touch; mean |grip(live) - grip(tactile dead)| "
          f"{gaps.mean():.3f} (the command spans -1..1); {int((gaps > FLIP).sum())} re-plans differ by more "
          f"than {FLIP} (a different decision: close on or hold)")
