"""Scripted experts with privileged state, and their hidden-variable-blind "oracle check" twins.

An expert reads the true scene (object pose, and the hidden value) from the robosuite env and
follows a short list of waypoints with smooth, speed-limited moves.  ``blind=True`` makes the
same script ignore the hidden value (it guesses or assumes the nominal one): that is the oracle
check that the decision really hinges on the hidden quantity (its success must sit near chance).

FragileExpert also has *observability probes* (``reactive="proprio"`` or ``"tactile"``): no hidden
value, the grip decided only from what a learned policy observes (``observation.state`` or
``observation.tactile``): close until the contact signal fires, then hold.  ``decide_every=8``
takes that decision only at the start of each 8-step chunk, as the default evaluation executes a
learned policy's chunks open loop.  They answer which observation can decide the grip in time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from robosuite.utils.transform_utils import mat2quat, quat2axisangle

from moss_plugins.sim.env import HOME_MAT, MossSimEnv
from moss_plugins.sim.scene import FINGER_HALF_RANGE, GRIP_SPEED, OSC_MAX_DELTA, TABLE_TOP_Z
from moss_plugins.sim.tasks import START_X, BoardWipe, FragileGrasp, SortByWeight

OPEN, CLOSE, HOLD = -1.0, 1.0, 0.0
PAD_CONTACT_OFFSET = 0.0005  # finger joint q at which the pad face touches an object of half-width w: q = w + this
PAD_ABOVE_EEF = 0.0036  # m, the finger pads' centre above the eef site (their boxes reach 8 mm either side)
FINGER_SERVO_KP = 1000.0  # N/m, Panda gripper position actuator
GRIP_STEP = GRIP_SPEED * FINGER_HALF_RANGE  # finger target change per control step: 2 mm (FinePandaGripper)
CONTROL_HZ = 20
# Contact thresholds of the observability probes, fixed from the physics before any probe ran:
# a free finger closes at up to (finger target step) x CONTROL_HZ, 0.04 m/s on FragileGrasp
# (0.034 m/s measured, the servo lags); "moving" is half of that, "stalled" a quarter.
MOVING_FRACTION, STALL_FRACTION = 0.5, 0.25
# a free pad reads 0 N; the egg breaks at a mean pad force of 8 N (FragileGrasp.BREAK_N) and
# weighs ~0.5 N, so 1 N on a pad is contact, far below breaking
TOUCH_N = 1.0


class FingerStall:
    """Proprioceptive contact, from observation.state only: while the last executed gripper command
    is CLOSE (channel 9), both finger joints first move faster than MOVING_FRACTION of the free
    closing speed and then one moves slower than STALL_FRACTION of it (channels 7, 8).  Call it on
    every frame (it remembers "moved" within one close, as a policy's observation window would);
    a fresh one per episode.  ``grip_step``: the task's finger target step (m per control step)."""

    def __init__(self, grip_step: float = GRIP_STEP) -> None:
        free = grip_step * CONTROL_HZ
        self.moving_speed, self.stall_speed = MOVING_FRACTION * free, STALL_FRACTION * free
        self.moved = False

    def __call__(self, obs: dict) -> bool:
        state = obs["observation.state"]
        speed = np.abs(state[7:9])
        if state[9] <= 0.5:  # not closing: an overdamped finger starts slowly, so a new close starts over
            self.moved = False
            return False
        self.moved = self.moved or bool(speed.min() > self.moving_speed)
        return self.moved and bool(speed.min() < self.stall_speed)


class PadTouch:
    """Tactile contact, from observation.tactile only: a pad's summed force vector (its 5 units,
    [2, 5, 3] -> [2, 3]) exceeds TOUCH_N.  (``grip_step`` is accepted and unused.)"""

    def __init__(self, grip_step: float = GRIP_STEP) -> None:
        pass

    def __call__(self, obs: dict) -> bool:
        per_pad = obs["observation.tactile"].reshape(2, 5, 3).sum(axis=1)
        return bool(np.linalg.norm(per_pad, axis=1).max() > TOUCH_N)


CONTACT_SIGNALS = {"proprio": FingerStall, "tactile": PadTouch}  # name -> class of a per-episode signal


@dataclass
class Waypoint:
    pos: np.ndarray  # eef target (m, world)
    grip: float  # gripper command while moving there
    tol: float = 0.006  # reached when |eef - pos| < tol
    wait: int = 0  # extra steps to stay once reached
    speed: float = 0.03  # max m per control step
    quiet: bool = False  # no DART noise on the demonstrations while this waypoint runs (run_expert)


class WaypointExpert:
    """Follows waypoints with a P controller on position and on orientation (toward HOME_MAT)."""

    def __init__(self, env: MossSimEnv, blind: bool = False, seed=None):
        self.env, self.blind = env, blind
        self.rng = np.random.default_rng(seed)
        self.plan: list[Waypoint] = []
        self.i = 0
        self.waited = 0
        self.t = 0  # control steps acted so far
        self.obs: dict | None = None  # the observation act() was last given
        self.acting: Waypoint | None = None  # the waypoint act() last steered to
        self.last_grip = 0.0  # the gripper command act() last returned

    def reset(self) -> None:
        self.plan = self.make_plan()
        self.i, self.waited, self.t = 0, 0, 0

    def make_plan(self) -> list[Waypoint]:
        raise NotImplementedError

    def grip_command(self, wp: Waypoint) -> float:
        return wp.grip

    def done_waiting(self, wp: Waypoint) -> bool:
        """Whether the reached waypoint ``wp`` is over (after its ``wait`` steps)."""
        return self.waited >= wp.wait

    def act(self, obs: dict | None = None) -> np.ndarray:
        self.obs = obs
        sim = self.env.sim_env
        if self.i >= len(self.plan):
            wp = self.plan[-1]
        else:
            wp = self.plan[self.i]
        err = wp.pos - sim.eef_pos
        dist = np.linalg.norm(err)
        if self.i < len(self.plan) and dist < wp.tol:
            if self.done_waiting(wp):
                self.i, self.waited = self.i + 1, 0
            else:
                self.waited += 1
        self.acting = wp
        step = np.r_[_limit(err[:2], wp.speed), _limit(err[2:], wp.speed)]  # z separately: a sweep keeps its press
        rot = quat2axisangle(mat2quat(HOME_MAT @ sim.eef_mat.T))  # rotation taking current to home (world)
        action = np.zeros(7)
        action[:3] = np.clip(step / OSC_MAX_DELTA[0], -1, 1)
        action[3:6] = np.clip(0.5 * rot / OSC_MAX_DELTA[3], -1, 1)
        action[6] = self.last_grip = self.grip_command(wp)
        self.t += 1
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
    the grip command goes to HOLD once there, 1-2 steps after the pads touch.

    ``reactive="proprio"`` / ``"tactile"`` is an observability probe instead: it never reads the
    hidden width; while a CLOSE waypoint runs it closes until ``CONTACT_SIGNALS[reactive](obs)``
    fires and then holds (latched until the gripper opens).  ``decide_every=k`` re-decides only
    on steps t = 0, k, 2k, ... and keeps that command in between (k-step open-loop chunks)."""

    SQUEEZE = 0.0025  # m past contact: ~2-5 N with the 1000 N/m finger servo
    CLOSE_WAIT = 14  # steps the grasp waypoint lasts: the close from fully open, and the squeeze
    APPROACH_GRIP = OPEN  # the gripper command on the way to the egg
    # the eef's grasp height below the body origin, one for every egg (the body sits at one height;
    # the egg's equator is w - NOMINAL above it, +-5 mm): a little low, so the pads meet the small
    # eggs above and the large below it
    GRASP_BELOW_BODY = 0.004
    RELEASE_ABOVE_REST = 0.012  # m above where the body rests on the dish (its height is w-independent)
    QUIET_AT_THE_OBJECT = False  # no DART noise while descending to the object and closing on it
    LIFT_ON_HOLD = False  # end the grasp waypoint once the grip command is HOLD, not after CLOSE_WAIT

    def __init__(self, env: MossSimEnv, blind: bool = False, seed=None, reactive: str | None = None,
                 decide_every: int = 1, quiet_at_object: bool | None = None):
        if reactive is not None and reactive not in CONTACT_SIGNALS:
            raise ValueError(f"reactive must be one of {sorted(CONTACT_SIGNALS)} or None, got '{reactive}'")
        if reactive is not None and blind:
            raise ValueError("reactive probes read no hidden value already; blind=True makes no sense with them")
        if int(decide_every) != decide_every or decide_every < 1:
            raise ValueError(f"decide_every must be a positive int (steps per grip decision), got {decide_every}")
        if decide_every != 1 and reactive is None:
            raise ValueError(f"decide_every={decide_every} needs reactive='proprio' or 'tactile'")
        super().__init__(env, blind=blind, seed=seed)
        self.reactive, self.decide_every = reactive, int(decide_every)
        if quiet_at_object is not None:  # this expert's demonstrations only; the class keeps the task's default
            self.QUIET_AT_THE_OBJECT = bool(quiet_at_object)

    def reset(self) -> None:
        super().reset()
        self.holding = False  # the probe's latch: contact seen during this grasp
        self.closing_command = CLOSE  # the probe's last decision, kept between decision steps
        self.grip_step = self.env.task.grip_speed * FINGER_HALF_RANGE  # finger target change per CLOSE step
        self.contact = CONTACT_SIGNALS[self.reactive](self.grip_step) if self.reactive else None

    def make_plan(self):
        task: FragileGrasp = self.env.task
        pos, _ = task.object_pose(self.env.sim_env)
        if self.reactive is None:
            if self.blind:  # guess the size class, take the middle of its range
                w = float(np.mean(task.SIZES[int(self.rng.integers(2))]))
            else:
                w = task.hidden["half_width"]
            self.q_target = w + PAD_CONTACT_OFFSET - self.SQUEEZE
        grasp_z = pos[2] - self.GRASP_BELOW_BODY
        up = grasp_z + 0.08
        dish = np.r_[task.DISH_XY, TABLE_TOP_Z + 0.008 + task.REST_HEIGHT + self.RELEASE_ABOVE_REST]
        self.grasp = Waypoint(np.r_[pos[:2], grasp_z], CLOSE, tol=0.01, wait=self.CLOSE_WAIT, quiet=self.QUIET_AT_THE_OBJECT)
        return [
            Waypoint(np.r_[pos[:2], grasp_z + 0.04], self.APPROACH_GRIP, tol=0.01),
            Waypoint(np.r_[pos[:2], grasp_z], self.APPROACH_GRIP, tol=0.004, speed=0.015, quiet=self.QUIET_AT_THE_OBJECT),
            self.grasp,
            Waypoint(np.r_[pos[:2], up], CLOSE, tol=0.01, wait=3, speed=0.015),
            Waypoint(np.r_[dish[:2], up], CLOSE, tol=0.01),
            Waypoint(dish, CLOSE, tol=0.005, speed=0.012),
            Waypoint(dish, OPEN, tol=0.02, wait=8),
            Waypoint(np.r_[dish[:2], up], OPEN, tol=0.01),
        ]

    def done_waiting(self, wp: Waypoint) -> bool:
        """LIFT_ON_HOLD: the grasp is over once the grip has been HOLD for a step, which the next
        observation shows (observation.state's last command), so a policy can read when to lift."""
        if self.LIFT_ON_HOLD and wp is self.grasp and self.acting is wp and self.last_grip == HOLD:
            return True
        return super().done_waiting(wp)

    def grip_command(self, wp):
        if wp.grip != CLOSE:
            self.holding, self.closing_command = False, CLOSE
            return wp.grip
        if self.reactive is not None:
            return self.reactive_command()
        ctrl = self.env.sim_env.sim.data.ctrl[self._finger1()]
        return CLOSE if ctrl - self.grip_step / 2 > self.q_target else HOLD

    def reactive_command(self) -> float:
        """The probe's grip: from the observations only (never the hidden width, never the sim).
        The signal sees every frame; the decision is taken on steps t = 0, k, 2k, ... only."""
        seen = self.contact(self.obs)
        if self.t % self.decide_every == 0 and not self.holding:
            self.holding = seen
            self.closing_command = HOLD if self.holding else CLOSE
        return self.closing_command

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


class SoftGraspExpert(FragileExpert):
    """FragileExpert for SoftGrasp: the fingers start pre-shaped (kept while approaching) and
    close at a quarter of the speed; the squeeze goes into the compliant cup."""

    SQUEEZE = 0.0027  # m past contact: ~3 N held (2.8-3.1 N measured) through the 100 kN/m servo into the wall
    GRASP_BELOW_BODY = PAD_ABOVE_EEF  # the pads' centre at the cup's mid-height
    # set the cup down rather than drop it: released 12 mm up, a cup tilted in the grip fell onto the
    # opening pad's edge (13 N, "broken", on one seed in 20)
    RELEASE_ABOVE_REST = 0.003
    # DART noise jiggled the pre-shaped pads, 2.5 mm clear of a large cup, into its wall (up to 4 deg of
    # tilt: the touch shown in the cup's pose); without any, learned policies stopped executing
    # (round 6): the noise stays everywhere but at the cup
    QUIET_AT_THE_OBJECT = True
    # the expert's 40-step hold looked the same on every step, so when to lift was not in what a
    # policy observes; it lifts once its HOLD shows in the state
    LIFT_ON_HOLD = True
    CLOSE_WAIT = 40  # 25-29 steps of close from the pre-shape to a small cup, then the squeeze
    APPROACH_GRIP = HOLD


EXPERTS = {"SortByWeight": SortExpert, "FragileGrasp": FragileExpert, "BoardWipe": WipeExpert,
           "SoftGrasp": SoftGraspExpert}


def grasp_tasks() -> list[str]:
    """The tasks whose expert is a FragileExpert: the ones with probes and ``quiet_at_object``."""
    return sorted(t for t, c in EXPERTS.items() if issubclass(c, FragileExpert))


def refuse_unless_grasp_task(task: str, what: str) -> None:
    """ValueError "<what> for <the grasp tasks>, not '<task>'" unless ``task`` is one of them;
    ``what`` names the option with its verb ("quiet_at_object exists")."""
    if task not in grasp_tasks():
        raise ValueError(f"{what} for {', '.join(grasp_tasks())}, not '{task}'")


def make_expert(env: MossSimEnv, blind: bool = False, seed=None, reactive: str | None = None,
                decide_every: int = 1, quiet_at_object: bool | None = None) -> WaypointExpert:
    """The task's expert; ``reactive``/``decide_every`` pick an observability probe (FragileExpert);
    ``quiet_at_object`` (FragileExpert) overrides whether DART noise pauses while the expert descends
    to the object and closes on it (None: the task's own, FragileGrasp False, SoftGrasp True)."""
    cls = EXPERTS[env.task_name]
    if reactive is None and decide_every == 1 and quiet_at_object is None:
        return cls(env, blind=blind, seed=seed)
    refuse_unless_grasp_task(env.task_name, "quiet_at_object exists" if quiet_at_object is not None
                             else "observability probes (reactive=) exist")
    return cls(env, blind=blind, seed=seed, reactive=reactive, decide_every=decide_every,
               quiet_at_object=quiet_at_object)


def perturb(action: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """DART-style noise (Laskey et al. 2017) on the executed translation: a ~ N(a*, scale^2) on
    dx dy dz (in action units, 1 = 3 cm), rotation and gripper untouched.  [7] -> [7]"""
    out = np.array(action, dtype=np.float32)
    out[:3] = np.clip(out[:3] + rng.normal(0.0, scale, size=3), -1.0, 1.0)
    return out


def run_expert(env: MossSimEnv, seed: int, blind: bool = False, on_frame=None, action_noise: float = 0.0,
               reactive: str | None = None, decide_every: int = 1, quiet_at_object: bool | None = None) -> dict:
    """One episode; ``on_frame(obs, action)`` sees every frame with the expert's action.  Returns
    the final info + steps.  ``reactive``/``decide_every``: an observability probe (make_expert).

    ``action_noise`` > 0 executes a perturbed action (``perturb``) while ``on_frame`` still gets
    the expert's own action for the state the perturbation led to: the corrective label that
    teaches an imitator to recover from its own drift; not while a ``quiet`` waypoint runs
    (``quiet_at_object``: see make_expert)."""
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0 (std in action units), got {action_noise}")
    obs, info = env.reset(seed=seed)
    expert = make_expert(env, blind=blind, seed=[seed, 7919], reactive=reactive, decide_every=decide_every,
                         quiet_at_object=quiet_at_object)  # own rng stream
    expert.reset()
    noise_rng = np.random.default_rng([seed, 104729])
    for t in range(env.horizon):
        action = expert.act(obs)
        if on_frame is not None:
            on_frame(obs, action)
        quiet = expert.acting is not None and expert.acting.quiet  # a waypoint that takes no noise
        executed = perturb(action, noise_rng, action_noise) if action_noise > 0 and not quiet else action
        obs, _, terminated, truncated, info = env.step(executed)
        if terminated or truncated:
            break
    info["steps"] = t + 1
    return info


def success_rates(task: str, episodes: int, seed: int = 0, blind: bool = False, reactive: str | None = None,
                  decide_every: int = 1) -> dict:
    """Expert (or blind oracle-check, or observability probe) success over seeds seed..seed+episodes-1."""
    env = MossSimEnv(task)
    try:
        infos = [run_expert(env, seed=s, blind=blind, reactive=reactive, decide_every=decide_every)
                 for s in range(seed, seed + episodes)]
    finally:
        env.close()
    fails: dict[str, int] = {}
    for i in infos:
        if not i["success"]:
            fails[i["failure"]] = fails.get(i["failure"], 0) + 1
    return {"task": task, "blind": blind, "reactive": reactive, "decide_every": decide_every, "episodes": episodes,
            "successes": sum(i["success"] for i in infos), "failures": fails}


POLICIES = ("expert", "blind", *CONTACT_SIGNALS)  # what main() can run: the probes by their signal's name


def main(argv=None) -> None:
    """python -m moss_plugins.sim.demonstrators --episodes 50: expert and blind success per task.

    --policies expert blind proprio tactile [--decide-every 8] adds the observability probes
    (FragileGrasp-style tasks), --out FILE.json keeps the rows."""
    import argparse

    from moss_core.io import atomic_write_json
    from moss_plugins.sim.experiment.stats import wilson_interval
    from moss_plugins.sim.tasks import TASKS

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    p.add_argument("--policies", nargs="*", default=["expert", "blind"], choices=POLICIES)
    p.add_argument("--decide-every", type=int, default=1, help="probes: steps per grip decision (8 = chunked)")
    p.add_argument("--out", default=None, help="write the rows as JSON")
    args = p.parse_args(argv)
    rows = []
    print(f"{'task':<16} {'policy':<16} {'success':>9} {'95% CI':>13}  failures")
    for task in args.tasks:
        for policy in args.policies:
            probe = policy if policy in CONTACT_SIGNALS else None
            r = success_rates(task, args.episodes, args.seed, blind=policy == "blind", reactive=probe,
                              decide_every=args.decide_every if probe else 1)
            lo, hi = wilson_interval(r["successes"], r["episodes"])
            name = {"blind": "blind (oracle)"}.get(policy, policy)
            if probe:
                name += f" /{args.decide_every}"
            rows.append({**r, "policy": name, "seed": args.seed, "ci95": [lo, hi]})
            print(f"{task:<16} {name:<16} {r['successes']:>4}/{r['episodes']:<4} {lo:6.0%}-{hi:4.0%}  {r['failures']}",
                  flush=True)
    if args.out:
        atomic_write_json(args.out, rows)


if __name__ == "__main__":
    main()
