"""Which observation channels change when the pads touch the object, without tactile?  One scene, the
object resized small vs large, identical actions (expert approach, then CLOSE); per step the max
|difference| per channel group.  drive: 'v2' (the task's own) or 'v1' (the task's servo gain with
1acc476's damping 500 and force limit 20; on 1acc476 itself, the egg, that was round 5's first drive)."""

import sys
import numpy as np
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.demonstrators import make_expert

task, drive = sys.argv[1], sys.argv[2]
env = MossSimEnv(task)
t = env.task
m = env.sim_env.sim.model
if drive == "v1":
    for name in env.sim_env.robot.gripper["right"].actuators:
        a = m.actuator_name2id(name)
        m.dof_damping[m.jnt_dofadr[m.actuator_trnid[a][0]]] = 500.0
        m.actuator_forcerange[a] = (-20.0, 20.0)
groups = {
    "eef_pos": ("observation.state", slice(0, 3)),
    "eef_rot": ("observation.state", slice(3, 6)),
    "opening": ("observation.state", slice(6, 7)),
    "finger_v": ("observation.state", slice(7, 9)),
    "egg_pos": ("observation.environment_state", slice(0, 3)),
    "egg_quat": ("observation.environment_state", slice(3, 7)),
    "eef-egg": ("observation.environment_state", slice(7, 10)),
}
seed = 1
runs = {}
for size in (0, 1):
    obs, _ = env.reset(seed=seed)
    w = float(np.mean(t.SIZES[size]))
    t.set_half_width(env.sim_env, w)
    env.sim_env.sim.forward()
    if size == 0:
        ex = make_expert(env)
        ex.reset()
        actions = []
        while ex.i < 2:
            actions.append(ex.act(obs))
            obs, *_ = env.step(actions[-1])
        n0 = len(actions)
        for _ in range(22):
            a = ex.act(obs)
            a[6] = 1.0
            actions.append(a)
            obs, *_ = env.step(a)
        env.reset(seed=seed)
        t.set_half_width(env.sim_env, w)
        env.sim_env.sim.forward()
    frames = []
    for a in actions:
        obs, *_ = env.step(a)
        f = env.task._pad_normal(env.sim_env, env.task.item_geoms)
        frames.append((obs, f))
    runs[size] = frames
print(f"{task} drive {drive}: close starts at step {n0}; F = pad force small / large egg")
for k in range(n0 - 1, len(actions)):
    (a, fa), (b, fb) = runs[0][k], runs[1][k]
    d = {g: np.abs(a[key][sl] - b[key][sl]).max() for g, (key, sl) in groups.items()}
    print(f"step {k:3d} F {fa:4.1f}/{fb:4.1f} " + " ".join(f"{g} {v:.1e}" for g, v in d.items()))
env.close()
