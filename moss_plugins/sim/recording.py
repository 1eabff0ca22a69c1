"""One evaluation episode recorded to a rerun .rrd file (what `moss eval --rerun` writes).

Per control step: camera frame (when rendered), every physical signal, the state; at each
re-plan: the predicted action chunk, each stream's predicted future window m_{t+1:t+H} (on the
same step axis as the measurements that follow), and the action tokens' attention mass on each
physical stream per layer (standardised over the episode when the file closes); success or
failure (with its reason) as events.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def record_episode(policy, task: str, seed: int, path: str | Path, n_action_steps: int = 8,
                   dead: Sequence[str] = (), zero: Sequence[str] = (), render: bool = True) -> dict:
    """Run one closed-loop episode of ``policy`` (a MossPolicy) on ``task`` and record it.

    -> {"seed", "success", "failure", "steps", "path"}.  Rendering falls back to no camera when
    offscreen GL is unavailable."""
    from moss_core.viz.rerun_recording import EpisodeRecorder
    from moss_plugins.sim.env import MossSimEnv

    try:
        env = MossSimEnv(task, render=render)
    except Exception:  # no offscreen GL here: record without the camera
        env = MossSimEnv(task, render=False)
    specs = env.specs
    policy.capture = True
    recorder = EpisodeRecorder(path, {m: list(s.channel_names) if s.channel_names else s.dim
                                      for m, s in specs.items()},
                               member_names=policy.model.member_names, fps=env.fps,
                               episode_name=f"{task} seed {seed}")
    blank = {f"observation.{m}" for m in (*dead, *zero)}

    def frame_of(obs):
        frame = {k: (np.zeros_like(v) if k in blank else v) for k, v in obs.items()}
        frame["task"] = env.instruction
        return frame

    try:
        obs, info = env.reset(seed=seed)
        policy.reset()
        step, done = 0, False
        while not done:
            out = policy.predict_action(frame_of(obs), dead=tuple(dead))
            recorder.log_step(step, obs, prediction=out)
            recorder.log_event(step, "replan")
            chunk = np.asarray(out.actions)
            n = min(max(1, n_action_steps), len(chunk))
            for j, action in enumerate(chunk[:n]):
                obs, _, terminated, truncated, info = env.step(action)
                step += 1
                done = terminated or truncated
                if done:
                    break
                if j < n - 1:
                    policy.build_batch(frame_of(obs), dead=tuple(dead))  # keeps the past windows whole
                    recorder.log_step(step, obs)
        recorder.log_step(step, obs)
        if info["success"]:
            recorder.log_event(step, "success")
        else:
            recorder.log_event(step, "failure", info["failure"])
    finally:
        recorder.close()
        env.close()
    return {"seed": int(seed), "success": bool(info["success"]), "failure": info["failure"], "steps": step,
            "path": str(path)}
