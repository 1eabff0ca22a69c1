"""Which observation lets the no-physics base succeed on SoftGrasp?  Evaluate the base checkpoint with
one observation channel group hidden at a time (50 episodes, seeds 300000+, 8 actions per chunk)."""

import json
import sys
import torch
from moss_core.policy import MossPolicy
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.evaluate import run_episode

torch.set_num_threads(1)
ckpt, which, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
policy = MossPolicy.from_checkpoint(ckpt)
env = MossSimEnv("SoftGrasp")
orig = env._observe
ref = {}


def observe(rs_obs):
    obs = orig(rs_obs)
    s, e = obs["observation.state"].copy(), obs["observation.environment_state"].copy()
    if not ref:
        ref.update(state=s.copy(), env=e.copy())
    if which == "finger_vel":
        s[7:9] = 0.0
    elif which == "opening":
        s[6] = ref["state"][6]
    elif which == "finger_all":
        s[6:9] = [ref["state"][6], 0.0, 0.0]
    elif which == "egg_pose_before_lift":
        if e[2] < ref["env"][2] + 0.005:  # egg not lifted yet: show it where it lay at reset
            eef = e[7:10] + e[0:3]
            e[0:7] = ref["env"][0:7]
            e[7:10] = eef - ref["env"][0:3]
    obs["observation.state"], obs["observation.environment_state"] = s, e
    return obs


env._observe = observe
_reset = env.reset


def reset(**kw):
    ref.clear()
    return _reset(**kw)


env.reset = reset
recs = [run_episode(env, policy, seed=300000 + i) for i in range(n)]
ok = sum(r["success"] for r in recs)
fails = {}
for r in recs:
    if not r["success"]:
        fails[r["failure"]] = fails.get(r["failure"], 0) + 1
print(json.dumps({"hidden": which, "successes": ok, "episodes": n, "failures": fails}))
