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


def record_episode(policy, task: str, seed: int, path: str | Path, n_action_steps: int = 8,
                   dead: Sequence[str] = (), zero: Sequence[str] = (), render: bool = True) -> dict:
    """Run one closed-loop episode of ``policy`` (a MossPolicy) on ``task`` and record it.

    -> {"seed", "success", "failure", "steps", "path"}.  Rendering falls back to no camera when
    offscreen GL is unavailable."""
    from moss_core.viz.rerun_recording import EpisodeRecorder
    from moss_plugins.sim.env import MossSimEnv
    from moss_plugins.sim.evaluate import run_episode

    try:
        env = MossSimEnv(task, render=render)
    except Exception:  # no offscreen GL here: record without the camera
        env = MossSimEnv(task, render=False)
    policy.capture = True
    recorder = EpisodeRecorder(path, {m: list(s.channel_names) if s.channel_names else s.dim
                                      for m, s in env.specs.items()},
                               member_names=policy.model.member_names, fps=env.fps,
                               episode_name=f"{task} seed {seed}")

    def on_step(step, obs, prediction):
        recorder.log_step(step, obs, prediction=prediction)
        if prediction is not None:
            recorder.log_event(step, "replan")

    try:
        result = run_episode(env, policy, seed, n_action_steps, dead, zero, on_step=on_step)
        if result["success"]:
            recorder.log_event(result["steps"], "success")
        else:
            recorder.log_event(result["steps"], "failure", result["failure"])
    finally:
        recorder.close()
        env.close()
    return {**result, "path": str(path)}
