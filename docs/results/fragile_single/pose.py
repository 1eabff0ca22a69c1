"""Where a FragileGrasp/SoftGrasp policy meets the object, and how far it closes.

    python docs/results/fragile_single/pose.py TASK EPISODES SEED OUT.json CHECKPOINT... [--expert]

Per episode (8 actions per chunk, the default execution; ``--expert`` runs the privileged scripted
expert instead, once, on the first checkpoint's env): at the first frame a pad presses the object
(> 0.05 N), the end effector's offset from the object along the pads' axis (``dy``, m) and in height
(``dz``), and the finger target the grip reaches in the 15 steps after (``ctrl``, m; the privileged
expert's 0.018 on a small egg, 0.026 on a large one).  A policy that averages the two grips closes
to between them; one that commits to a guess, as the blind expert does, closes to one of the two.
Prints one line per episode and a summary per checkpoint; writes every record to OUT.json.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from moss_core.policy import MossPolicy
from moss_plugins.sim.demonstrators import run_expert
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.evaluate import run_episode
from moss_plugins.sim.recording import policy_env_kwargs

TOUCH_N = 0.05  # pad force (N) that counts as the first touch


def trace_episode(env, run) -> dict:
    """Run one episode (``run()``) while logging, per control step, the finger target, the mean pad
    force on the object and both positions -> the episode's pose and grip at the first touch."""
    task, sim = env.task, env.sim_env
    finger = sim.sim.model.actuator_name2id("gripper0_right_gripper_finger_joint1")
    log = []
    step = env.step

    def logged(action):
        out = step(action)
        pos, _ = task.object_pose(sim)
        log.append((float(sim.sim.data.ctrl[finger]), float(task._pad_normal(sim, task.item_geoms)),
                    np.array(sim.eef_pos), np.array(pos)))
        return out

    env.step = logged
    try:
        ok, failure = run()
    finally:
        del env.step
    touched = [i for i, x in enumerate(log) if x[1] > TOUCH_N]
    rec = {"large": int(task.hidden["large"]), "success": bool(ok), "failure": failure,
           "peak_force": max(x[1] for x in log), "lifted": float(max(x[3][2] for x in log) - log[0][3][2])}
    if touched:
        i = touched[0]
        offset = log[i][2] - log[i][3]
        rec.update(touched=True, dy=float(offset[1]), dz=float(offset[2]), ctrl=min(x[0] for x in log[i:i + 15]))
    else:
        rec.update(touched=False, dy=None, dz=None, ctrl=min(x[0] for x in log))
    return rec


def summary(name: str, recs: list[dict]) -> str:
    hit = [r for r in recs if r["touched"]]
    dy = np.abs([r["dy"] for r in hit])
    grips = {c: [r["ctrl"] for r in hit if r["large"] == c] for c in (0, 1)}
    return (f"{name}: success {sum(r['success'] for r in recs)}/{len(recs)}; touched {len(hit)}; "
            f"|dy| median {1e3 * np.median(dy):.1f} mm, > 3 mm on {int((dy > 0.003).sum())}; grip target on "
            f"small {np.round(np.percentile(grips[0], [10, 50, 90]), 4).tolist() if grips[0] else '-'}, "
            f"large {np.round(np.percentile(grips[1], [10, 50, 90]), 4).tolist() if grips[1] else '-'} (p10/50/90, m)")


def main(argv: list[str]) -> None:
    expert = "--expert" in argv
    task, episodes, seed, out, *ckpts = [a for a in argv if a != "--expert"]
    torch.set_num_threads(1)
    results = {}
    for ckpt in ckpts[:1] if expert else ckpts:
        policy = MossPolicy.from_checkpoint(ckpt)
        env = MossSimEnv(task, **policy_env_kwargs(policy, ()))
        name = "privileged expert" if expert else ckpt
        recs = []
        for s in range(int(seed), int(seed) + int(episodes)):
            if expert:
                def run(s=s):
                    info = run_expert(env, s)
                    return info["success"], info["failure"]
            else:
                def run(s=s):
                    rec = run_episode(env, policy, s, n_action_steps=8)
                    return rec["success"], rec["failure"]
            rec = {"seed": s, **trace_episode(env, run)}
            recs.append(rec)
            print(json.dumps(rec), flush=True)
        env.close()
        results[name] = recs
        print(summary(name, recs), flush=True)
    with open(out, "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
