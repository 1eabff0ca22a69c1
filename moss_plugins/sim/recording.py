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


def policy_env_kwargs(policy, modalities: Sequence[str] = ()) -> dict:
    """MossSimEnv kwargs whose sensors follow the policy: its checkpoint's embodiment and streams
    (plus ``modalities``); a policy without a MossConfig (a stand-in) gets robosuite_panda."""
    config = getattr(getattr(policy, "model", None), "config", None)
    streams = list(getattr(policy, "modalities", ()))
    kwargs = {"modalities": tuple(dict.fromkeys([*streams, *modalities]))}
    if config is not None and getattr(config, "embodiment", None):
        kwargs["embodiment"] = config.embodiment
    return kwargs


def make_recording_env(task: str, render: bool = True, **env_kwargs):
    """A MossSimEnv with the camera when offscreen GL works, else without it."""
    from moss_core.specs import SpecError
    from moss_plugins.sim.env import MossSimEnv

    if render:
        try:
            return MossSimEnv(task, render=True, **env_kwargs)
        except (SpecError, KeyError):  # a modality or embodiment problem: no camera would fix it
            raise
        except Exception:  # no offscreen GL here: record without the camera
            pass
    return MossSimEnv(task, render=False, **env_kwargs)


def run_recorded_episode(env, policy, seed: int, path: str | Path, n_action_steps: int = 8,
                         dead: Sequence[str] = (), zero: Sequence[str] = (), ensemble: int = 1,
                         ensemble_decay: float = 0.01, inpaint: int = 0) -> dict:
    """One closed-loop episode of ``policy`` (a MossPolicy) on ``env``, recorded while it runs.

    -> run_episode's record plus "path".  This *is* the evaluated episode: ``moss eval --rerun``
    counts it among its results rather than simulating it a second time."""
    from moss_core.viz.rerun_recording import EpisodeRecorder
    from moss_plugins.sim.evaluate import run_episode

    capture = getattr(policy, "capture", False)
    policy.capture = True
    recorder = EpisodeRecorder(path, {m: list(s.channel_names) if s.channel_names else s.dim
                                      for m, s in env.specs.items()},
                               member_names=policy.model.member_names, fps=env.fps,
                               episode_name=f"{env.task_name} seed {seed}")

    def on_step(step, obs, prediction):
        recorder.log_step(step, obs, prediction=prediction)
        if prediction is not None:
            recorder.log_event(step, "replan")

    try:
        result = run_episode(env, policy, seed, n_action_steps, dead, zero, on_step=on_step, ensemble=ensemble,
                             ensemble_decay=ensemble_decay, inpaint=inpaint)
        if result["success"]:
            recorder.log_event(result["steps"], "success")
        else:
            recorder.log_event(result["steps"], "failure", result["failure"])
    finally:
        recorder.close()
        policy.capture = capture
    return {**result, "path": str(path)}


def record_episode(policy, task: str, seed: int, path: str | Path, n_action_steps: int = 8,
                   dead: Sequence[str] = (), zero: Sequence[str] = (), render: bool = True,
                   modalities: Sequence[str] = ()) -> dict:
    """Run one closed-loop episode of ``policy`` (a MossPolicy) on ``task`` and record it.

    The env's sensors follow the policy's checkpoint (embodiment and streams, plus ``modalities``).
    -> {"seed", "success", "failure", "steps", "path", ...}.  Rendering falls back to no camera when
    offscreen GL is unavailable."""
    env = make_recording_env(task, render, **policy_env_kwargs(policy, modalities))
    try:
        return run_recorded_episode(env, policy, seed, path, n_action_steps, dead, zero)
    finally:
        env.close()
