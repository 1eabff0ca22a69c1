"""``MossSimEnv``: a gymnasium env around one task's robosuite scene.

robosuite's own GymWrapper fails gymnasium's ``check_env`` (metadata None, horizon reported as
termination), so this class speaks gymnasium directly.

Observation (a ``spaces.Dict``; all float32 unless noted):
    observation.state              [10] eef position (3), eef orientation as axis-angle relative to HOME_MAT (3),
                                        gripper opening (1), finger joint velocities (2), the last executed
                                        gripper command after the dead band (1: -1 open, 0 hold, +1 close)
    observation.environment_state  [10] visible scene features: object position (3),
                                        quaternion xyzw (4), eef minus object (3); never the hidden value
    observation.<modality>         [d]  one per sensor adapter (tactile 30, torque 7, wrench 6, ...)
    observation.images.agentview   [h, w, 3] uint8, only with ``render=True``
Action: [7] in [-1, 1]: OSC_POSE delta (dx dy dz droll dpitch dyaw, scaled to 3 cm / 0.2 rad)
        and the gripper (sign: +1 closes, -1 opens, 0 holds).
info: "success" bool, "failure" str (see tasks.FAILURES), "hidden" dict, "task" str,
      "progress" {phase: bool} (tasks.Task.phases, latched: how far the episode got).
"""

from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from moss_plugins.sim.scene import MossTableEnv, gripper_command
from moss_plugins.sim.sensors.adapter import SensorAdapterError, build_adapter, call_adapter, check_reading, saturate
from moss_plugins.sim.tasks import ENV_STATE_DIM, TASKS, Task

STATE_DIM = 10
ACTION_DIM = 7
EMBODIMENT = "robosuite_panda"
HOME_MAT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # gripper pointing down, fingers along y


def unknown_task_message(name: str) -> str:
    import difflib

    msg = f"unknown task '{name}'; known tasks: {', '.join(sorted(TASKS))}"
    close = difflib.get_close_matches(name, list(TASKS), n=1, cutoff=0.4)
    return msg + (f" (did you mean '{close[0]}'?)" if close else "")


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise KeyError(unknown_task_message(name))
    return TASKS[name]()


def resolve_embodiment(embodiment=EMBODIMENT):
    """An EmbodimentSpec (name, TOML path or spec) that this env can simulate.

    It must be of family "robosuite" with the Panda's action [7] and state [10]; its sensors may
    differ from ``robosuite_panda`` (a third-party modality with a robosuite adapter)."""
    from moss_core.builder import resolve_embodiment as resolve

    emb = resolve(embodiment)
    if emb.family != "robosuite":
        raise SensorAdapterError(f"embodiment '{emb.name}' has family '{emb.family}'; the sim needs family 'robosuite'")
    if (emb.action.dim, emb.state.dim) != (ACTION_DIM, STATE_DIM):
        raise SensorAdapterError(f"embodiment '{emb.name}' has action/state dims ({emb.action.dim}, {emb.state.dim}); "
                                 f"the sim's Panda has ({ACTION_DIM}, {STATE_DIM})")
    return emb


def resolve_modalities(extra: Sequence[str] = (), embodiment=EMBODIMENT) -> dict:
    """The embodiment's modalities plus ``extra`` ones, name -> ModalitySpec (embodiment order first)."""
    from moss_core.registry import REGISTRY

    emb = resolve_embodiment(embodiment)
    names = list(emb.sensors) + [m for m in extra if m not in emb.sensors]
    return {n: REGISTRY.get("modalities", n) for n in names}


class MossSimEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str = "SortByWeight", modalities: Sequence[str] = (), render: bool = False,
                 camera_size: int = 84, render_mode: str | None = None, embodiment=EMBODIMENT):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode '{render_mode}' not in {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.images = bool(render or render_mode == "rgb_array")
        self.task = make_task(task)
        self.task_name = task
        self.camera_size = camera_size
        self.embodiment = resolve_embodiment(embodiment)
        self.specs = resolve_modalities(modalities, self.embodiment)  # before the scene: errors come cheap
        self.sim_env = MossTableEnv(self.task, render=self.images, camera_size=camera_size)
        self.sensors = {}
        self.raw_readings: dict[str, np.ndarray] = {}  # last reading before saturation, per modality
        try:
            for name, spec in self.specs.items():
                adapter = build_adapter(name, spec, self.sim_env)
                self.sensors[name] = adapter
                if getattr(adapter, "average_substeps", False):
                    self.sim_env.substep_hooks.append(lambda n=name, a=adapter: call_adapter(n, a.substep))
        except Exception:
            self.sim_env.close()
            raise
        box = lambda d: spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float32)  # noqa: E731
        obs = {"observation.state": box(STATE_DIM), "observation.environment_state": box(ENV_STATE_DIM)}
        obs.update({spec.key: box(spec.dim) for spec in self.specs.values()})
        if self.images:
            obs["observation.images.agentview"] = spaces.Box(0, 255, (camera_size, camera_size, 3), np.uint8)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.fps = self.sim_env.control_freq
        self.horizon = self.task.horizon
        self._t = 0
        self._noise_rng = np.random.default_rng()  # re-drawn from the seed at every reset (Task.STATE_NOISE)
        self._grip = 0.0  # last executed gripper command (-1, 0, +1); 0 before the first step
        self._last_image = None

    @property
    def instruction(self) -> str:
        return self.task.instruction

    # -- observation ------------------------------------------------------------------------
    def _state(self) -> np.ndarray:
        from robosuite.utils.transform_utils import mat2quat, quat2axisangle

        env = self.sim_env
        q = env.gripper_qpos()
        # orientation relative to the gripper-down home pose: near 0 and continuous (the absolute
        # axis-angle of a downward gripper sits at |angle| ~ pi, where it flips sign)
        rel = quat2axisangle(mat2quat(HOME_MAT.T @ env.eef_mat))
        # The gripper integrates its command into a finger target that runs on past a contact, so the
        # opening alone cannot tell "releasing" from "still holding" for the ~10 steps an OPEN takes to
        # move pressed fingers; the last command can.  It is the policy's own output, no hidden value.
        return np.concatenate([env.eef_pos, rel, [q[0] - q[1]], env.gripper_qvel(), [self._grip]]).astype(np.float32)

    def _observe(self, rs_obs: dict | None) -> dict:
        state, env_state = self._state(), self.task.environment_state(self.sim_env)
        if self.task.measures_with_noise:
            state, env_state = self.task.add_measurement_noise(state, env_state, self._noise_rng)
        obs = {"observation.state": state, "observation.environment_state": env_state}
        for name, adapter in self.sensors.items():
            spec = self.specs[name]
            raw = check_reading(name, call_adapter(name, adapter.read), adapter.dim)
            self.raw_readings[name] = raw
            obs[spec.key] = saturate(spec, raw)  # the device clips at its range (spec.range)
        if self.images:
            img = rs_obs["agentview_image"][::-1].copy()  # OpenGL rows run bottom-up
            obs["observation.images.agentview"] = img.astype(np.uint8)
            self._last_image = obs["observation.images.agentview"]
        return obs

    def _info(self, status) -> dict:
        return {"success": bool(status.success), "failure": status.failure, "hidden": dict(self.task.hidden),
                "task": self.instruction, "is_success": bool(status.success), "progress": dict(self.task.progress)}

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.task.rng = self.np_random
        rs_obs = self.sim_env.reset()
        if self.task.measures_with_noise:  # its own stream, drawn after the scene's: the scene stays the seed's
            self._noise_rng = np.random.default_rng(self.np_random.integers(2**63))
        for name, adapter in self.sensors.items():
            call_adapter(name, adapter.reset)  # also drops what the reset's settling substeps accumulated
        self._t = 0
        self._grip = 0.0
        self.task.reset_progress()
        return self._observe(rs_obs), self._info(self.task.status(self.sim_env))

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        rs_obs, _, _, _ = self.sim_env.step(action)
        self._grip = float(gripper_command(action[6]))
        self._t += 1
        self.task.step_update(self.sim_env)
        self.task.update_progress(self.sim_env)
        status = self.task.status(self.sim_env)
        truncated = self._t >= self.horizon and not status.done
        if truncated:
            status.failure = "timeout"
        info = self._info(status)
        return self._observe(rs_obs), float(status.success), bool(status.done), bool(truncated), info

    def render(self):
        return self._last_image

    def close(self):
        self.sim_env.close()
