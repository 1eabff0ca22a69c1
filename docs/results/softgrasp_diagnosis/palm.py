"""What touches the object before the pads do?  One scene, the object resized to the small and the large
class's middle, the expert's approach and descent for the small one replayed on both; per step the
max |difference| of the object's position, the eef's, and which geoms touch the object's collision geom.

    python docs/results/softgrasp_diagnosis/palm.py FragileGrasp    # the palm strikes the large egg
    python docs/results/softgrasp_diagnosis/palm.py SoftGrasp       # nothing but the table / the foot"""

import sys

import numpy as np

from moss_plugins.sim.demonstrators import make_expert
from moss_plugins.sim.env import MossSimEnv

task_name = sys.argv[1]
env = MossSimEnv(task_name)
t = env.task
seed = 1


def reset(size: int):
    obs, _ = env.reset(seed=seed)
    t.set_half_width(env.sim_env, float(np.mean(t.SIZES[size])))
    env.sim_env.sim.forward()
    return obs


obs = reset(0)
expert = make_expert(env)
expert.reset()
actions = []
while expert.i < 2:  # approach and descend
    actions.append(expert.act(obs))
    obs, *_ = env.step(actions[-1])
runs = {}
for size in (0, 1):
    reset(size)
    m, d = env.sim_env.sim.model, env.sim_env.sim.data
    rows = []
    for a in actions:
        obs, *_ = env.step(a)
        touching = sorted({m.geom_id2name(c.geom2 if c.geom1 == t.collision_geom else c.geom1)
                           for c in d.contact[: d.ncon] if t.collision_geom in (c.geom1, c.geom2)})
        rows.append((obs["observation.environment_state"][:3].copy(), env.sim_env.eef_pos.copy(), touching))
    runs[size] = rows
print(f"{task_name}, seed {seed}: object position / eef differences, small vs large; what touches each")
for k, ((p0, e0, n0), (p1, e1, n1)) in enumerate(zip(runs[0], runs[1])):
    print(f"step {k:2d} object {np.abs(p0 - p1).max():.1e} eef {np.abs(e0 - e1).max():.1e} "
          f"eef z {e0[2]:.4f}  small: {n0}  large: {n1}")
env.close()
