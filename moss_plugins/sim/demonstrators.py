"""Scripted experts with privileged state, and their hidden-variable-blind "oracle check" twins.

An expert reads the true scene (object pose, and the hidden value) from the robosuite env and
follows a short list of waypoints with smooth, speed-limited moves.  ``blind=True`` makes the
same script ignore the hidden value (it guesses or assumes the nominal one): that is the oracle
check that the decision really hinges on the hidden quantity (its success must sit near chance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from robosuite.utils.transform_utils import mat2quat, quat2axisangle

from moss_plugins.sim.env import HOME_MAT, MossSimEnv
from moss_plugins.sim.scene import OSC_MAX_DELTA, TABLE_TOP_Z
from moss_plugins.sim.tasks import START_X, BoardWipe, FragileGrasp, SortByWeight

OPEN, CLOSE, HOLD = -1.0, 1.0, 0.0
PAD_CONTACT_OFFSET = 0.0005  # finger joint q at which the pad face touches an object of half-width w: q = w + this
FINGER_SERVO_KP = 1000.0  # N/m, Panda gripper position actuator
GRIP_STEP = 0.002  # finger target change per control step (FinePandaGripper speed 0.1 x 0.04 m / 2)


@dataclass
class Waypoint:
    pos: np.ndarray  # eef target (m, world)
    grip: float  # gripper command while moving there
    tol: float = 0.006  # reached when |eef - pos| < tol
    wait: int = 0  # extra steps to stay once reached
    speed: float = 0.03  # max m per control step


class WaypointExpert:
    """Follows waypoints with a P controller on position and on orientation (toward HOME_MAT)."""

    def __init__(self, env: MossSimEnv, blind: bool = False, seed=None):
        self.env, self.blind = env, blind
        self.rng = np.random.default_rng(seed)
        self.plan: list[Waypoint] = []
        self.i = 0
        self.waited = 0

    def reset(self) -> None:
        self.plan = self.make_plan()
        self.i, self.waited = 0, 0

    def make_plan(self) -> list[Waypoint]:
        raise NotImplementedError

    def grip_command(self, wp: Waypoint) -> float:
        return wp.grip

    def act(self, obs: dict | None = None) -> np.ndarray:
        sim = self.env.sim_env
        if self.i >= len(self.plan):
            wp = self.plan[-1]
        else:
            wp = self.plan[self.i]
        err = wp.pos - sim.eef_pos
        dist = np.linalg.norm(err)
        if self.i < len(self.plan) and dist < wp.tol:
            if self.waited >= wp.wait:
                self.i, self.waited = self.i + 1, 0
            else:
                self.waited += 1
        step = np.r_[_limit(err[:2], wp.speed), _limit(err[2:], wp.speed)]  # z separately: a sweep keeps its press
        rot = quat2axisangle(mat2quat(HOME_MAT @ sim.eef_mat.T))  # rotation taking current to home (world)
        action = np.zeros(7)
        action[:3] = np.clip(step / OSC_MAX_DELTA[0], -1, 1)
        action[3:6] = np.clip(0.5 * rot / OSC_MAX_DELTA[3], -1, 1)
        action[6] = self.grip_command(wp)
        return action.astype(np.float32)


def _limit(v: np.ndarray, speed: float) -> np.ndarray:
    n = np.linalg.norm(v)
    return v if n <= speed else v * (speed / n)


class SortExpert(WaypointExpert):
    def make_plan(self):
        task: SortByWeight = self.env.task
        pos, _ = task.object_pose(self.env.sim_env)
        heavy = task.hidden["heavy"] > 0.5 if not self.blind else bool(self.rng.integers(2))
        y = task.target_y(heavy)
        grasp_z = pos[2] + 0.004
        up = grasp_z + 0.06
        return [
            Waypoint(np.r_[pos[:2], grasp_z + 0.04], OPEN, tol=0.01),
            Waypoint(np.r_[pos[:2], grasp_z], OPEN, tol=0.004, speed=0.015),
            Waypoint(np.r_[pos[:2], grasp_z], CLOSE, tol=0.01, wait=11),
            Waypoint(np.r_[pos[:2], up], CLOSE, tol=0.01, wait=5, speed=0.015),  # hold: sensing window
            Waypoint(np.r_[START_X, y, up], CLOSE, tol=0.01),
            Waypoint(np.r_[START_X, y, grasp_z + 0.005], CLOSE, tol=0.006, speed=0.015),
            Waypoint(np.r_[START_X, y, grasp_z + 0.005], OPEN, tol=0.02, wait=8),
            Waypoint(np.r_[START_X, y, up], OPEN, tol=0.01),
        ]


class FragileExpert(WaypointExpert):
    """Closes the fingers to a target q = w + offset - squeeze, w the (true or guessed) half-width;
    the grip command goes to HOLD once there, 1-2 steps after the pads touch."""

    SQUEEZE = 0.0025  # m past contact: ~2-5 N with the 1000 N/m finger servo

    def make_plan(self):
        task: FragileGrasp = self.env.task
        pos, _ = task.object_pose(self.env.sim_env)
        if self.blind:  # guess the size class, take the middle of its range
            w = float(np.mean(task.SIZES[int(self.rng.integers(2))]))
        else:
            w = task.hidden["half_width"]
        self.q_target = w + PAD_CONTACT_OFFSET - self.SQUEEZE
        # one grasp height for every egg (the body sits at one height; the egg's equator is w - NOMINAL
        # above it, +-5 mm): a little low, so the pads meet the small eggs above and the large below it
        grasp_z = pos[2] - 0.004
        up = grasp_z + 0.08
        dish = np.r_[task.DISH_XY, TABLE_TOP_Z + 0.008 + task.NOMINAL + 0.012]  # body height is w-independent
        return [
            Waypoint(np.r_[pos[:2], grasp_z + 0.04], OPEN, tol=0.01),
            Waypoint(np.r_[pos[:2], grasp_z], OPEN, tol=0.004, speed=0.015),
            Waypoint(np.r_[pos[:2], grasp_z], CLOSE, tol=0.01, wait=14),
            Waypoint(np.r_[pos[:2], up], CLOSE, tol=0.01, wait=3, speed=0.015),
            Waypoint(np.r_[dish[:2], up], CLOSE, tol=0.01),
            Waypoint(dish, CLOSE, tol=0.005, speed=0.012),
            Waypoint(dish, OPEN, tol=0.02, wait=8),
            Waypoint(np.r_[dish[:2], up], OPEN, tol=0.01),
        ]

    def grip_command(self, wp):
        if wp.grip != CLOSE:
            return wp.grip
        ctrl = self.env.sim_env.sim.data.ctrl[self._finger1()]
        return CLOSE if ctrl - GRIP_STEP / 2 > self.q_target else HOLD

    def _finger1(self) -> int:
        m = self.env.sim_env.sim.model
        return m.actuator_name2id("gripper0_right_gripper_finger_joint1")


class WipeExpert(WaypointExpert):
    """Closed fingers down to the (true or nominal) surface minus a press depth, then sweep +y."""

    PRESS = 0.002  # m commanded below the contact height: ~20 N with the task's compliant z gain
    DESCENT = 0.0025  # m per control step while feeling for the board
    TIP = 0.0098  # the fingertips touch when the eef site is this far above the surface

    def make_plan(self):
        task: BoardWipe = self.env.task
        h = task.hidden["height"] if not self.blind else task.NOMINAL
        top = TABLE_TOP_Z + h
        z = top + self.TIP - self.PRESS
        y0, y1 = task.MARKS_Y[0] - 0.035, task.MARKS_Y[-1] + 0.035  # stay clear of the board edge (0.16)
        # fast only down to just above the highest possible board, then one slow constant-speed
        # descent until contact: when the descent ends is what the wrench tells, nothing earlier does
        clear = TABLE_TOP_Z + task.HEIGHTS[1] + 0.012
        return [
            Waypoint(np.r_[START_X, y0, clear + 0.02], CLOSE, tol=0.01),
            Waypoint(np.r_[START_X, y0, clear], CLOSE, tol=0.003, speed=0.015),
            Waypoint(np.r_[START_X, y0, z], CLOSE, tol=0.004, wait=3, speed=self.DESCENT),  # touch down slowly
            Waypoint(np.r_[START_X, y1, z], CLOSE, tol=0.01, speed=0.01),
            Waypoint(np.r_[START_X, y1, top + 0.05], CLOSE, tol=0.01),
        ]


EXPERTS = {"SortByWeight": SortExpert, "FragileGrasp": FragileExpert, "BoardWipe": WipeExpert}


def make_expert(env: MossSimEnv, blind: bool = False, seed=None) -> WaypointExpert:
    return EXPERTS[env.task_name](env, blind=blind, seed=seed)


def perturb(action: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """DART-style noise (Laskey et al. 2017) on the executed translation: a ~ N(a*, scale^2) on
    dx dy dz (in action units, 1 = 3 cm), rotation and gripper untouched.  [7] -> [7]"""
    out = np.array(action, dtype=np.float32)
    out[:3] = np.clip(out[:3] + rng.normal(0.0, scale, size=3), -1.0, 1.0)
    return out


def run_expert(env: MossSimEnv, seed: int, blind: bool = False, on_frame=None, action_noise: float = 0.0) -> dict:
    """One episode; ``on_frame(obs, action)`` sees every frame with the expert's action.  Returns
    the final info + steps.

    ``action_noise`` > 0 executes a perturbed action (``perturb``) while ``on_frame`` still gets
    the expert's own action for the state the perturbation led to: the corrective label that
    teaches an imitator to recover from its own drift."""
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0 (std in action units), got {action_noise}")
    obs, info = env.reset(seed=seed)
    expert = make_expert(env, blind=blind, seed=[seed, 7919])  # its own stream, independent of the scene
    expert.reset()
    noise_rng = np.random.default_rng([seed, 104729])
    for t in range(env.horizon):
        action = expert.act(obs)
        if on_frame is not None:
            on_frame(obs, action)
        executed = perturb(action, noise_rng, action_noise) if action_noise > 0 else action
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            break
    info["steps"] = t + 1
    return info


def success_rates(task: str, episodes: int, seed: int = 0, blind: bool = False) -> dict:
    """Expert (or blind oracle-check) success over seeds seed..seed+episodes-1."""
    env = MossSimEnv(task)
    try:
        infos = [run_expert(env, seed=s, blind=blind) for s in range(seed, seed + episodes)]
    finally:
        env.close()
    fails: dict[str, int] = {}
    for i in infos:
        if not i["success"]:
            fails[i["failure"]] = fails.get(i["failure"], 0) + 1
    return {"task": task, "blind": blind, "episodes": episodes, "successes": sum(i["success"] for i in infos),
            "failures": fails}


def main(argv=None) -> None:
    """python -m moss_plugins.sim.demonstrators --episodes 50: expert and blind success per task."""
    import argparse

    from moss_plugins.sim.experiment.stats import wilson_interval
    from moss_plugins.sim.tasks import TASKS

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    args = p.parse_args(argv)
    print(f"{'task':<14} {'policy':<14} {'success':>9} {'95% CI':>13}  failures")
    for task in args.tasks:
        for blind in (False, True):
            r = success_rates(task, args.episodes, args.seed, blind)
            lo, hi = wilson_interval(r["successes"], r["episodes"])
            name = "blind (oracle)" if blind else "expert"
            print(f"{task:<14} {name:<14} {r['successes']:>4}/{r['episodes']:<4} {lo:6.0%}-{hi:4.0%}  {r['failures']}",
                  flush=True)


if __name__ == "__main__":
    main()
