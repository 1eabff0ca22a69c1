"""Per task and size class: steps from the first tactile touch (TOUCH_N) to the break under a constant CLOSE,
and the sampled finger speed before contact vs after it (the kinematic signature of contact)."""

import importlib.util
from pathlib import Path

import numpy as np

from moss_plugins.sim.env import MossSimEnv

# the tests' contact helpers (run from the repository root)
spec = importlib.util.spec_from_file_location("tc", Path("tests/test_sim_contact.py"))
tc = importlib.util.module_from_spec(spec)
spec.loader.exec_module(tc)

for task in ("FragileGrasp", "SoftGrasp"):
    env = MossSimEnv(task)
    for large in (False, True):
        for seed in [s for s in range(60) if (env.reset(seed=s)[1]["hidden"]["large"] > 0.5) == large][:3]:
            fr = tc.squeeze_until_broken(env, seed)
            touch = next(i for i, f in enumerate(fr) if f["touch"])
            free = np.mean([f["speed"].min() for f in fr[max(touch - 4, 0) : touch - 1]])
            after = [round(float(f["speed"].min() / free), 2) for f in fr[touch:]]
            forces = [round(float(f["force"]), 1) for f in fr[touch:]]
            print(f"{task:12s} large={large} seed={seed} touch->break {len(fr) - 1 - touch} steps; speed after touch / free: {after}; force: {forces}")
    env.close()
