"""Why does a learned SoftGrasp policy drop small cups?  Two measurements on one checkpoint.

1. Per small cup of the results file: the opening at the policy's first HOLD and the largest
   tactile reading before it.  A drop that holds at a large cup's opening with tactile 0 has
   stopped closing without a touch.
2. The same small cups again with the policy's sampling noise drawn from other seeds (the scene
   is the env seed's, unchanged): if the early HOLD is the sampler's choice, dropped and held
   cups trade places at about the same rate.

    python docs/results/softgrasp_diagnosis/dropped.py RUN/runs/moss_tactile_s0/final \\
        RUN/results/moss_tactile__s0__SoftGrasp.json"""

import json
import sys

import numpy as np
import torch

from moss_core.policy import MossPolicy
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.evaluate import run_episode

NOISE_SHIFT = 7919  # policy noise seed = env seed + this, in part 2
HELD_SHOWN = 12  # held small cups traced beside the dropped ones in part 1

torch.set_num_threads(1)
checkpoint, results = sys.argv[1], json.load(open(sys.argv[2]))
policy = MossPolicy.from_checkpoint(checkpoint)
env = MossSimEnv("SoftGrasp")
small = [e for e in results["per_episode"] if e["hidden"]["large"] == 0.0]
dropped = [e["seed"] for e in small if e["failure"] == "dropped"]
held = [e["seed"] for e in small if e["success"]]


class ShiftedNoise:
    """The policy, its sampling noise seeded from env seed + shift instead of the env seed."""

    def __init__(self, inner, shift: int):
        self.inner, self.shift = inner, shift

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def reset(self, seed=None):
        self.inner.reset(seed=seed + self.shift)


print("1. the first HOLD (state channel 9 turning 0 after CLOSE)")
print("seed    outcome  half-width  HOLD at step  opening at HOLD  max tactile before")
for seed in dropped + held[:HELD_SHOWN]:
    frames = []
    rec = run_episode(env, policy, seed, 8, on_step=lambda t, obs, p: frames.append(
        (obs["observation.state"].copy(), float(np.abs(obs["observation.tactile"]).sum()))))
    state = np.array([s for s, _ in frames])
    tactile = np.array([t for _, t in frames])
    holds = [t for t in range(1, len(state)) if state[t, 9] == 0 and state[t - 1, 9] > 0.5]
    h = holds[0] if holds else len(state) - 1
    print(f"{seed}  {rec['failure'] or 'held':8s} {rec['hidden']['half_width'] * 1e3:6.2f} mm  {h:12d}  "
          f"{state[h, 6] * 1e3:12.2f} mm  {tactile[: h + 1].max():10.2f} N")

print(f"\n2. the same cups, policy noise seed = env seed + {NOISE_SHIFT}")
for name, seeds in (("dropped", dropped), ("held", held[: len(dropped)])):
    outcomes = [run_episode(env, ShiftedNoise(policy, NOISE_SHIFT), s, 8)["failure"] or "held" for s in seeds]
    print(f"{len(seeds)} small cups {name} on their own noise -> {outcomes.count('dropped')} dropped, "
          f"{outcomes.count('held')} held on other noise: {outcomes}")
