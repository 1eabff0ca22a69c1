import sys
import numpy as np
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.demonstrators import make_expert

task = sys.argv[1]
reactive = None if sys.argv[2] == "expert" else sys.argv[2]
every = int(sys.argv[3])
env = MossSimEnv(task)
m = env.sim_env.sim.model
a1 = m.actuator_name2id("gripper0_right_gripper_finger_joint1")
for seed in [int(s) for s in sys.argv[4:]]:
    obs, info = env.reset(seed=seed)
    ex = make_expert(env, reactive=reactive, decide_every=every) if reactive else make_expert(env, blind=False)
    ex.reset()
    print("seed", seed, info["hidden"], "q0", env.sim_env.gripper_qpos())
    for t in range(env.horizon):
        a = ex.act(obs)
        obs, _, term, trunc, info = env.step(a)
        s = obs["observation.state"]
        tac = np.linalg.norm(obs["observation.tactile"].reshape(2, 5, 3).sum(1), axis=1).max()
        f = env.task._pad_normal(env.sim_env, env.task.item_geoms)
        if ex.i == 2 or (ex.i == 3 and t % 3 == 0) or t % 10 == 0:
            print(
                f"t{t:3d} wp{ex.i} cmd{a[6]:+.0f} u{env.sim_env.sim.data.ctrl[a1]:.4f} q{env.sim_env.gripper_qpos()[0]:.4f} "
                f"v{s[7]:+.4f},{s[8]:+.4f} F{f:5.2f} tac{tac:5.2f}"
            )
        if term or trunc:
            break
    print("->", info["success"], info["failure"], "steps", t + 1, "peak", round(env.task.peak_force, 2))
env.close()
