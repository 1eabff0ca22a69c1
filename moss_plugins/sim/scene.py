"""The robosuite side: one ManipulationEnv (Panda on a table, OSC_POSE) whose objects, hidden
variable and success check come from a :class:`~moss_plugins.sim.tasks.Task`.

robosuite 1.5 has no SingleArmEnv; custom tasks subclass ``ManipulationEnv`` directly.
Hidden variables are applied at reset on the compiled model (``body_mass``, ``geom_size``) so no
episode pays for an XML rebuild (``hard_reset=False``).
"""

from __future__ import annotations

import copy

import numpy as np
from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.grippers import GRIPPER_MAPPING, PandaGripper
from robosuite.models.tasks import ManipulationTask

TABLE_TOP_Z = 0.8
TABLE_SIZE = (0.8, 0.8, 0.05)

# OSC gains: much stiffer than robosuite's default kp=150 so that a payload barely sags
# (DESIGN.md: a 1 kg cube hung 6 cm low at kp=150, leaking mass into the state).
OSC_KP = (1500.0, 1500.0, 1500.0, 300.0, 300.0, 300.0)
OSC_MAX_DELTA = (0.03, 0.03, 0.03, 0.2, 0.2, 0.2)  # m and rad per control step at input 1


GRIP_DEADBAND = 0.5  # |gripper command| below this holds the fingers' target


def gripper_command(action):
    """The ternary command the gripper acts on: +1 closes, -1 opens, 0 holds (|action| < GRIP_DEADBAND)."""
    action = np.asarray(action, dtype=float)
    return np.where(np.abs(action) >= GRIP_DEADBAND, np.sign(action), 0.0)


GRIP_SPEED = 0.1  # fraction of the finger command's [-1, 1] range moved per control step (stock Panda: 0.2)
FINGER_HALF_RANGE = 0.02  # m of finger target per unit of that command (ctrlrange 0..0.04 m)


class FinePandaGripper(PandaGripper):
    """Panda gripper whose command moves 0.1 of its range per control step (stock: 0.2),

    so grip force can be set in ~2 N steps (finger servo kp=1000 N/m, 0.04 m range).  A task may
    set another rate (``Task.grip_speed``; MossTableEnv sets ``step_fraction``).

    The command is ternary with a dead band: > GRIP_DEADBAND closes, < -GRIP_DEADBAND opens,
    anything between holds.  robosuite's Panda gripper acts on sign(command), so "hold" needs an
    exact 0.0, which a learned (regressed, sampled) action never is."""

    step_fraction = GRIP_SPEED

    @property
    def speed(self):
        return self.step_fraction

    def format_action(self, action):
        return super().format_action(gripper_command(action))


GRIPPER_MAPPING.setdefault("FinePandaGripper", FinePandaGripper)


def controller_config(kp=OSC_KP, damping=1.0) -> dict:
    cfg = copy.deepcopy(load_composite_controller_config(controller="BASIC", robot="Panda"))
    arm = cfg["body_parts"]["right"] if "right" in cfg["body_parts"] else cfg["body_parts"]["arms"]["right"]
    arm.update(kp=list(kp), damping_ratio=np.asarray(damping, dtype=float), output_max=list(OSC_MAX_DELTA), output_min=[-x for x in OSC_MAX_DELTA])
    return cfg


class MossTableEnv(ManipulationEnv):
    """Panda + table + the task's objects.  ``task`` supplies the task-specific hooks."""

    def __init__(self, task, control_freq: int = 20, render: bool = False, camera_size: int = 84, seed=None):
        self.task = task
        self.substep_hooks: list = []  # called after every physics substep (sensor filters), see _update_observables
        self.table_offset = np.array((0.0, 0.0, TABLE_TOP_Z))
        super().__init__(
            robots="Panda",
            controller_configs=controller_config(getattr(task, "osc_kp", OSC_KP), getattr(task, "osc_damping", 1.0)),
            gripper_types="FinePandaGripper",
            initialization_noise=None,
            use_camera_obs=render,
            has_renderer=False,
            has_offscreen_renderer=render,
            control_freq=control_freq,
            lite_physics=True,
            horizon=task.horizon,
            ignore_done=True,
            hard_reset=False,
            camera_names="agentview",
            camera_heights=camera_size,
            camera_widths=camera_size,
            seed=seed,
        )

    # -- model ---------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        robot = self.robots[0]
        robot.gripper["right"].step_fraction = getattr(self.task, "grip_speed", GRIP_SPEED)
        robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](TABLE_SIZE[0]))
        arena = TableArena(table_full_size=TABLE_SIZE, table_friction=(1.0, 5e-3, 1e-4), table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[robot.robot_model],
            mujoco_objects=self.task.build_objects(self),
        )

    def _setup_references(self):
        super()._setup_references()
        self.task.setup_references(self)

    def _update_observables(self, force=False):
        """robosuite calls this after every physics substep (``sim.step2()``) and, with force=True, at reset.

        Substep hooks (the task's force accumulators, then the sensor adapters in modality order) run
        here, after ``mj_step2``, because only then do ``data.contact`` and ``data.efc_force`` describe
        the same solve.  robosuite's ``lite_physics`` splits each substep into ``mj_step1`` (collision:
        a new contact list) -> ``_pre_action`` (ctrl) -> ``mj_step2`` (constraint solve); read in
        ``_pre_action``, ``mj_contactForce`` indexed last substep's ``efc_force`` with this substep's
        contact addresses and reported up to 63 kN on a pad that holds a block with 5 N."""
        super()._update_observables(force)
        if force:
            return
        self.task.substep_update(self)  # every physics substep: forces the control-rate view would alias
        for hook in self.substep_hooks:
            hook()

    def _reset_internal(self):
        super()._reset_internal()
        self.task.reset_scene(self)

    # -- helpers used by tasks, experts and sensors ----------------------------------------
    @property
    def robot(self):
        return self.robots[0]

    @property
    def eef_pos(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.robot.eef_site_id["right"]])

    @property
    def eef_mat(self) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.robot.eef_site_id["right"]]).reshape(3, 3)

    def gripper_qpos(self) -> np.ndarray:
        return np.array(self.sim.data.qpos[self.robot._ref_gripper_joint_pos_indexes["right"]])

    def gripper_qvel(self) -> np.ndarray:
        return np.array(self.sim.data.qvel[self.robot._ref_gripper_joint_vel_indexes["right"]])

    def contact_force(self, geoms_a: set[int], geoms_b: set[int] | None = None) -> np.ndarray:
        """Sum of contact forces (world frame, N) acting between geom sets a and b (b=None: anything)."""
        import mujoco

        m, d = self.sim.model._model, self.sim.data._data
        total = np.zeros(3)
        buf = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in geoms_a and (geoms_b is None or g2 in geoms_b):
                sign = -1.0  # contact frame normal points from geom1 to geom2: force on geom1 is -f
            elif g2 in geoms_a and (geoms_b is None or g1 in geoms_b):
                sign = 1.0
            else:
                continue
            mujoco.mj_contactForce(m, d, i, buf)
            frame = c.frame.reshape(3, 3)  # rows: normal, tangent1, tangent2
            total += sign * (frame.T @ buf[:3])
        return total

    def reward(self, action=None):
        return 0.0  # the gymnasium env computes task status once per step

    def _check_success(self):
        return bool(self.task.status(self).success)
