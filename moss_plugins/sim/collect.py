"""Scripted-expert demonstrations written as a LeRobot v3 dataset.

    from moss_plugins.sim.collect import collect
    summary = collect("SortByWeight", episodes=100, out="data/sort", seed=0)

Every frame stores observation.state, observation.environment_state, one observation.<modality>
per sensor, the action and (with ``render=True``) observation.images.agentview, with the task's
instruction as the frame's task string.  Every episode stores success, failure, hidden (JSON)
and seed.  ``episodes`` counts written episodes: by default only successful demonstrations are
kept, failed attempts are retried on the next seed (at most 3 x episodes attempts).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from moss_plugins.sim.env import ACTION_DIM, EMBODIMENT, STATE_DIM, MossSimEnv, make_task
from moss_plugins.sim.tasks import ENV_STATE_DIM

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_rx", "eef_ry", "eef_rz", "gripper_opening", "finger1_vel", "finger2_vel",
               "last_gripper_command"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
ENV_STATE_NAMES = ["obj_x", "obj_y", "obj_z", "obj_qx", "obj_qy", "obj_qz", "obj_qw", "eef_minus_obj_x",
                   "eef_minus_obj_y", "eef_minus_obj_z"]


def dataset_features(env: MossSimEnv) -> dict[str, dict[str, Any]]:
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": STATE_NAMES},
        "observation.environment_state": {"dtype": "float32", "shape": [ENV_STATE_DIM], "names": ENV_STATE_NAMES},
        "action": {"dtype": "float32", "shape": [ACTION_DIM], "names": ACTION_NAMES},
    }
    for spec in env.specs.values():
        names = list(spec.channel_names) if spec.channel_names else None
        feats[spec.key] = {"dtype": "float32", "shape": [spec.dim], "names": names}
    if env.images:
        feats["observation.images.agentview"] = {"dtype": "image", "shape": [env.camera_size, env.camera_size, 3],
                                                 "names": ["height", "width", "channels"]}
    return feats


def collect(task: str, episodes: int, out: str | Path, seed: int = 0, append: bool = False, render: bool = False,
            modalities: Sequence[str] = (), keep_failures: bool = False,
            on_episode: Callable[[int, dict], None] | None = None, action_noise: float | None = None,
            quiet_at_object: bool | None = None) -> dict[str, Any]:
    """Write ``episodes`` expert episodes to ``out`` -> {"written", "attempts", "successes", "path", ...}.

    ``action_noise`` > 0: noise-injected demonstrations (demonstrators.run_expert): the executed
    translation is perturbed, the stored action is the expert's corrective one; None: the task's
    ``demo_action_noise`` (0.1 on SortByWeight, FragileGrasp and SoftGrasp, 0 on BoardWipe).
    ``quiet_at_object`` (the grasp tasks): no such noise while the expert descends to the object
    and closes on it; None: the task's own (FragileGrasp noisy, SoftGrasp quiet)."""
    from moss_core.data.lerobot import LeRobotWriter

    from moss_plugins.sim.demonstrators import refuse_unless_grasp_task, run_expert

    if action_noise is None:
        action_noise = make_task(task).demo_action_noise  # unknown task -> KeyError listing the known ones
    make_task(task)
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes}")
    if quiet_at_object is not None:
        refuse_unless_grasp_task(task, "quiet_at_object exists")
    env = MossSimEnv(task, modalities=modalities, render=render)
    writer = LeRobotWriter.create(out, fps=env.fps, robot_type=EMBODIMENT, features=dataset_features(env),
                                  append=append)
    attempts = successes = written = 0
    s = seed
    failures: dict[str, int] = {}
    with writer:
        while written < episodes and attempts < 3 * episodes:
            frames: list[dict[str, np.ndarray]] = []

            def keep(obs, action):
                frames.append({**obs, "action": np.asarray(action, dtype=np.float32)})

            info = run_expert(env, seed=s, on_frame=keep, action_noise=action_noise, quiet_at_object=quiet_at_object)
            attempts += 1
            successes += info["success"]
            if not info["success"]:
                failures[info["failure"]] = failures.get(info["failure"], 0) + 1
            record = {"seed": s, "success": info["success"], "failure": info["failure"], "hidden": info["hidden"],
                      "steps": info["steps"]}
            if info["success"] or keep_failures:
                for f in frames:
                    writer.add_frame(f, task=env.instruction)
                writer.save_episode(meta={"success": bool(info["success"]), "failure": info["failure"],
                                          "hidden": info["hidden"], "seed": int(s)})
                written += 1
            if on_episode:
                on_episode(attempts - 1, record)
            s += 1
    env.close()
    return {"task": task, "path": str(out), "written": written, "attempts": attempts, "successes": successes,
            "failures": failures, "next_seed": s, "action_noise": action_noise, "quiet_at_object": quiet_at_object}
