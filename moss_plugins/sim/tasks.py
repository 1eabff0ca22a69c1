"""The tasks: what is on the table, what is hidden, and when an episode has succeeded or failed.

Every task hides one physical quantity that neither the camera nor ``observation.state`` /
``observation.environment_state`` shows; only physical feedback (torque, wrench, tactile) reveals it:

    SortByWeight   mass of an identical-looking block        -> place left if light, right if heavy
    FragileGrasp   size of the egg's contact surface           -> grip hard enough to hold, not to crack
    SoftGrasp      a soft cup's width, with a stiff, slow gripper: the fingers do not stall at
                   contact, so only touch tells it, and there is more than a chunk to react
    BoardWipe      height of the board's top surface           -> press within a force band while wiping

Where a hidden quantity is geometric, the *collision* geometry carries it and the *visual*
geometry stays the nominal one in every episode, so rendered frames do not give it away.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from robosuite.models.objects import BoxObject, CylinderObject, MujocoXMLObject
from robosuite.utils.transform_utils import convert_quat

from moss_core.io import atomic_write_text
from moss_plugins.sim.meshes import CACHE, egg_mesh, export_stl
from moss_plugins.sim.scene import FINGER_HALF_RANGE, GRIP_SPEED, TABLE_TOP_Z

START_X = -0.06  # objects start a little in front of the home eef (x = -0.10), to keep episodes short
ENV_STATE_DIM = 10  # object position (3), object quaternion xyzw (4), eef minus object position (3)
FAILURES = ("", "dropped", "broken", "wrong_side", "timeout", "marks_left", "too_much_force")


def failure_kind(task: Task | type[Task], failure: str) -> str:
    """"" on success, else "execution" or "decision" (``task.decision_failures``; everything
    else, ``timeout`` included, is an execution failure)."""
    if not failure:
        return ""
    return "decision" if failure in task.decision_failures else "execution"


@dataclass
class Status:
    success: bool = False
    failure: str = ""  # one of FAILURES; "" while running or on success
    done: bool = False


class Task:
    """Base: subclasses set the class attributes and implement the hooks."""

    name: str = ""
    instruction: str = ""
    horizon: int = 100
    hidden_names: tuple[str, ...] = ()
    # Per-phase progress: the phases an episode passes through, in order; each latches once reached
    # (so a timeout says where it stalled).
    phases: tuple[str, ...] = ()
    # The failure reasons a wrong guess of the hidden value produces (what the blind expert fails
    # by); every other failure, ``timeout`` in every task, is an execution failure.
    decision_failures: frozenset[str] = frozenset()
    # std of the DART noise on the demonstrations' executed translation (action units, 1 = 3 cm),
    # what ``moss collect`` uses unless told otherwise: the imitator sees states off the expert's
    # path, labelled with the expert's correction
    demo_action_noise: float = 0.0
    # finger command moved per control step (FinePandaGripper.step_fraction; x 0.02 m of target)
    grip_speed: float = GRIP_SPEED
    # Measurement noise (std) on what the policy observes, None = exact.  STATE_NOISE [10] per
    # observation.state channel; OBJECT_NOISE (position m, quaternion) on the object pose of
    # environment_state (eef minus object follows the noisy position).  The simulator's state is
    # exact, so without noise a learned policy can read contact from 1e-4 deviations no encoder or
    # pose tracker would show (SoftGrasp, round 6).
    STATE_NOISE: tuple[float, ...] | None = None
    OBJECT_NOISE: tuple[float, float] | None = None

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)
        self.hidden: dict[str, float] = {}
        self.object_body_id = -1
        self.progress: dict[str, bool] = {p: False for p in self.phases}

    @classmethod
    def execution_failures(cls) -> frozenset[str]:
        return frozenset(f for f in FAILURES if f and f not in cls.decision_failures)

    # hooks called by MossTableEnv
    def build_objects(self, env) -> list:
        raise NotImplementedError

    def setup_references(self, env) -> None:
        raise NotImplementedError

    def reset_scene(self, env) -> None:
        raise NotImplementedError

    def substep_update(self, env) -> None:
        """Called after every physics substep (accumulate forces over the control step)."""

    def step_update(self, env) -> None:
        """Called after every control step (track latched events: breaking, peak force, wiped marks)."""

    def status(self, env) -> Status:
        raise NotImplementedError

    def reset_progress(self) -> None:
        self.progress = {p: False for p in self.phases}

    def phases_now(self, env) -> dict[str, bool]:
        """Which phases hold at this control step (the env latches them into ``progress``)."""
        return {}

    def update_progress(self, env) -> None:
        """Called after every control step: latch the phases reached so far."""
        for p, now in self.phases_now(env).items():
            self.progress[p] = self.progress[p] or bool(now)

    def stalled_at(self) -> str:
        """The first phase not reached ("all_reached" when all were): where a failed episode stopped."""
        return next((p for p in self.phases if not self.progress.get(p)), "all_reached")

    # visible features
    def object_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array(env.sim.data.body_xpos[self.object_body_id])
        quat = convert_quat(np.array(env.sim.data.body_xquat[self.object_body_id]), to="xyzw")
        return pos, quat

    def environment_state(self, env) -> np.ndarray:
        pos, quat = self.object_pose(env)
        return np.concatenate([pos, quat, env.eef_pos - pos]).astype(np.float32)

    @property
    def measures_with_noise(self) -> bool:
        return self.STATE_NOISE is not None or self.OBJECT_NOISE is not None

    def add_measurement_noise(self, state: np.ndarray, env_state: np.ndarray, rng: np.random.Generator):
        """Noisy copies of observation.state [10] and environment_state [pos 3, quat xyzw 4, eef - pos 3]
        (STATE_NOISE, OBJECT_NOISE); the quaternion stays a unit one."""
        state, env_state = state.copy(), env_state.copy()
        if self.STATE_NOISE is not None:
            state += rng.normal(0.0, self.STATE_NOISE).astype(np.float32)
        if self.OBJECT_NOISE is not None:
            pos_std, quat_std = self.OBJECT_NOISE
            dp = rng.normal(0.0, pos_std, 3).astype(np.float32)
            q = env_state[3:7] + rng.normal(0.0, quat_std, 4).astype(np.float32)
            env_state[0:3] += dp
            env_state[3:7] = q / np.linalg.norm(q)
            env_state[7:10] -= dp
        return state, env_state

    def _set_free_pose(self, env, joint: str, pos, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        env.sim.data.set_joint_qpos(joint, np.concatenate([np.asarray(pos, float), np.asarray(quat_wxyz, float)]))

    def _object_geoms(self, env, obj) -> set[int]:
        return {env.sim.model.geom_name2id(g) for g in obj.contact_geoms}

    def _gripper_geoms(self, env) -> set[int]:
        g = env.robot.gripper["right"]
        names = [n for group in g.important_geoms.values() for n in group]
        return {env.sim.model.geom_name2id(n) for n in names}

    def _pad_normal(self, env, obj_geoms: set[int]) -> float:
        """Mean over the two pads of |force| the pads press on the object with (N)."""
        pads = [env.sim.model.geom_name2id(f"gripper0_right_finger{i}_pad_collision") for i in (1, 2)]
        forces = [np.linalg.norm(env.contact_force({p}, obj_geoms)) for p in pads]
        return float(np.mean(forces))

    def _resize_geom(self, env, gid: int, size, pos=None) -> None:
        """Resize a box, ellipsoid or cylinder geom of the compiled model, with its bounding volumes
        (MuJoCo's broad phase uses geom_rbound and geom_aabb; stale ones miss contacts).
        size: box half-sizes / ellipsoid semi-axes [3], cylinder (radius, half-height) [2]."""
        m = env.sim.model
        size = np.asarray(size, dtype=float)
        kind = int(m.geom_type[gid])
        if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            r, h = size
            m.geom_size[gid] = [r, h, 0.0]
            m._model.geom_aabb[gid] = [0.0, 0.0, 0.0, r, r, h]
            m.geom_rbound[gid] = float(np.hypot(r, h))
        else:
            m.geom_size[gid] = size
            m._model.geom_aabb[gid] = np.r_[0.0, 0.0, 0.0, size]
            m.geom_rbound[gid] = float(np.linalg.norm(size)) if kind == mujoco.mjtGeom.mjGEOM_BOX else float(size.max())
        if pos is not None:
            m._model.geom_pos[gid] = pos
            # a geom compiled at its body's frame is flagged "same frame" and its offset ignored
            m._model.geom_sameframe[gid] = 0  # mjSAMEFRAME_NONE

    def _pads_touch(self, env, obj_geoms: set[int], min_n: float = 0.2) -> bool:
        """Both finger pads press on the object with at least ``min_n`` (N)."""
        pads = [env.sim.model.geom_name2id(f"gripper0_right_finger{i}_pad_collision") for i in (1, 2)]
        return all(np.linalg.norm(env.contact_force({p}, obj_geoms)) >= min_n for p in pads)

    def _reset_gripper(self, env) -> None:
        env.robot.gripper["right"].current_action = np.zeros(2)  # robosuite keeps it across soft resets


# ----------------------------------------------------------------------------------------------
class SortByWeight(Task):
    """Lift an identical-looking block; light -> left zone (+y), heavy -> right zone (-y).

    Masses are capped (0.1 vs 0.5 kg) and the OSC is stiff, so the held block sags < 1 mm
    more when heavy (measured in tests); the torque / wrench difference is several N m / N.
    """

    name = "SortByWeight"
    instruction = "put the block on the left if it is light and on the right if it is heavy"
    horizon = 100
    hidden_names = ("mass",)
    LIGHT, HEAVY = 0.1, 0.5
    HALF = 0.022
    ZONE_Y = 0.13  # |y| of the zone centres
    ZONE_RADIUS = 0.06
    phases = ("reached", "grasped", "lifted", "placed")
    decision_failures = frozenset({"wrong_side"})
    demo_action_noise = 0.1
    LIFTED = 0.03  # m above its resting height

    def build_objects(self, env):
        self.block = BoxObject(name="block", size=[self.HALF] * 3, rgba=[0.8, 0.2, 0.2, 1.0], density=1000.0,
                               friction=(2.0, 0.005, 0.0001), solref=(0.004, 1.0))
        return [self.block]

    def setup_references(self, env):
        self.object_body_id = env.sim.model.body_name2id(self.block.root_body)
        self.block_geoms = self._object_geoms(env, self.block)
        self.base_mass = float(env.sim.model.body_mass[self.object_body_id])
        self.base_inertia = np.array(env.sim.model.body_inertia[self.object_body_id])

    def reset_scene(self, env):
        heavy = bool(self.rng.integers(2))
        mass = self.HEAVY if heavy else self.LIGHT
        self.hidden = {"mass": mass, "heavy": float(heavy)}
        env.sim.model.body_mass[self.object_body_id] = mass
        env.sim.model.body_inertia[self.object_body_id] = self.base_inertia * (mass / self.base_mass)
        xy = self.rng.uniform(-0.01, 0.01, size=2)
        self._set_free_pose(env, self.block.joints[0], [START_X + xy[0], xy[1], TABLE_TOP_Z + self.HALF])
        self._reset_gripper(env)
        env.sim.forward()

    def target_y(self, heavy: bool) -> float:
        return -self.ZONE_Y if heavy else self.ZONE_Y

    def status(self, env) -> Status:
        pos, _ = self.object_pose(env)
        on_table = pos[2] < TABLE_TOP_Z + self.HALF + 0.005
        touching = np.linalg.norm(env.contact_force(self._gripper_geoms(env), self.block_geoms)) > 1e-6
        if not on_table or touching:
            return Status()
        heavy = self.hidden["heavy"] > 0.5
        for side_heavy in (False, True):
            centre = np.array([START_X, self.target_y(side_heavy)])
            if np.linalg.norm(pos[:2] - centre) < self.ZONE_RADIUS:
                if side_heavy == heavy:
                    return Status(success=True, done=True)
                return Status(failure="wrong_side", done=True)
        if np.linalg.norm(pos[:2] - [START_X, 0.0]) > 0.06:  # left the start area but landed in no zone
            return Status(failure="dropped", done=True)
        return Status()

    def phases_now(self, env):
        pos, _ = self.object_pose(env)
        rel = env.eef_pos - pos
        grasped = self._pads_touch(env, self.block_geoms)
        rest_z = TABLE_TOP_Z + self.HALF
        in_zone = any(np.linalg.norm(pos[:2] - [START_X, self.target_y(h)]) < self.ZONE_RADIUS for h in (False, True))
        return {"reached": bool(np.linalg.norm(rel[:2]) < 0.01 and abs(rel[2]) < 0.015), "grasped": grasped,
                "lifted": bool(grasped and pos[2] > rest_z + self.LIFTED),
                "placed": bool(in_zone and pos[2] < rest_z + 0.005)}


# ----------------------------------------------------------------------------------------------
def _object_xml(model: str, geoms: str, half_height: float, horizontal_radius: float, stem: str, assets: str = "") -> Path:
    """An MJCF object file in the mesh cache: ``geoms`` in robosuite's body "object", with the bottom,
    top and horizontal-radius sites robosuite's MujocoXMLObject reads."""
    xml = f"""<mujoco model="{model}">
  {assets}
  <worldbody><body><body name="object">
{geoms}
  </body>
  <site rgba="0 0 0 0" size="0.002" pos="0 0 -{half_height}" name="bottom_site"/>
  <site rgba="0 0 0 0" size="0.002" pos="0 0 {half_height}" name="top_site"/>
  <site rgba="0 0 0 0" size="0.002" pos="{horizontal_radius} {horizontal_radius} 0" name="horizontal_radius_site"/>
  </body></worldbody>
</mujoco>"""
    path = CACHE / f"{stem}.xml"
    atomic_write_text(path, xml)
    return path


def _egg_xml(visual_radius: float, max_half_width: float, length_ratio: float) -> Path:
    """MJCF of an egg: trimesh mesh as the visual, an ellipsoid collision geom resized per episode.

    The collision ellipsoid is compiled at its largest size (bounding volumes are built at compile
    time, so it may only shrink at runtime)."""
    mesh = egg_mesh(radius=visual_radius, height_ratio=length_ratio)
    stl = export_stl(mesh, "egg")
    hz = (mesh.bounds[1, 2] - mesh.bounds[0, 2]) / 2
    # z also covers the runtime offset (w - visual_radius) that keeps the egg's body at one height
    big = (max_half_width * length_ratio, max_half_width, 2 * max_half_width - visual_radius)
    geoms = f"""    <geom type="ellipsoid" size="{big[0]} {big[1]} {big[2]}" density="400" friction="1.2 0.01 0.001"
          solref="0.004 1" group="0" rgba="1 1 1 0"/>
    <geom type="mesh" mesh="egg_mesh" euler="0 1.5708 0" contype="0" conaffinity="0" group="1"
          rgba="0.95 0.9 0.8 1"/>"""
    return _object_xml("egg", geoms, visual_radius, hz, f"egg_{visual_radius:.4f}_{max_half_width:.4f}",
                       assets=f'<asset><mesh file="{stl}" name="egg_mesh"/></asset>')


def _cup_xml(max_radius: float, half_height: float, visual_radius: float, density: float) -> Path:
    """MJCF of a cup standing upright: a wall cylinder (its radius resized per episode; compiled at
    the largest) that the pads squeeze, standing on a foot of one size that alone touches the table,
    so every cup rests on the same contacts whatever its width; the drawn cylinder has the nominal radius."""
    # a square foot (flat faces rest without the jitter of a cylinder's rim contacts), inside the
    # smallest wall; the wall's bottom clears the table by `gap`
    foot, foot_h, gap = 0.011, 0.001, 0.0005
    wall_h = half_height - foot_h - gap / 2
    wall_z = foot_h + gap / 2  # the wall's centre above the body's (its top stays at half_height)
    geoms = f"""    <geom name="wall" type="cylinder" size="{max_radius} {wall_h}" pos="0 0 {wall_z}" density="{density}"
          friction="1.2 0.01 0.001" group="0" rgba="1 1 1 0"/>
    <geom name="foot" type="box" size="{foot} {foot} {foot_h}" pos="0 0 {foot_h - half_height}" density="{density}"
          friction="1.2 0.01 0.001" group="0" rgba="1 1 1 0"/>
    <geom name="drawn" type="cylinder" size="{visual_radius} {half_height}" contype="0" conaffinity="0" group="1"
          mass="0" rgba="0.95 0.9 0.8 1"/>"""
    return _object_xml("cup", geoms, half_height, visual_radius,
                       f"cup_{max_radius:.4f}_{half_height:.4f}_{visual_radius:.4f}_{density:.0f}")


EGG_Y = -0.04


class FragileGrasp(Task):
    """Pick the egg (lying on its side, long axis along x) and place it on the dish, unbroken.

    Hidden: the egg's half-width w (small or large); the pads squeeze across y.  The collision
    ellipsoid sits (w - NOMINAL) above the body origin, so the body rests at one height for every w.  The egg
    breaks when the mean pad normal force exceeds BREAK_N.  The finger servo pushes
    ~1000 N/m x (w - command), so squeezing to a command fit for the other size either never
    touches (small egg: dropped) or cracks it (large egg: broken).
    """

    name = "FragileGrasp"
    instruction = "pick up the egg gently and place it on the dish"
    horizon = 100
    hidden_names = ("half_width",)
    SIZES = ((0.019, 0.021), (0.027, 0.029))  # half-width ranges (m): small, large
    NOMINAL = 0.024
    REST_HEIGHT = NOMINAL  # the body origin's height above the table at rest, the same for every w
    LENGTH_RATIO = 1.3
    BREAK_N = 8.0
    DISH_XY = np.array([START_X, 0.1])
    DISH_RADIUS = 0.06
    phases = ("reached", "closed", "lifted")
    # squeezing to the other size's grip cracks a large egg or lets a small one slip
    decision_failures = frozenset({"broken", "dropped"})
    demo_action_noise = 0.1
    LIFTED = 0.03  # m above its resting height

    def build_objects(self, env):
        self.item = self._make_item()  # the object grasped: here the egg
        self.dish = CylinderObject(name="dish", size=[self.DISH_RADIUS, 0.004], rgba=[0.3, 0.5, 0.8, 1], joints=None,
                                   friction=(1.5, 0.005, 0.0001))
        self.dish.get_obj().set("pos", f"{self.DISH_XY[0]} {self.DISH_XY[1]} {TABLE_TOP_Z + 0.004}")
        return [self.item, self.dish]

    def _make_item(self):
        return MujocoXMLObject(str(_egg_xml(self.NOMINAL, self.SIZES[1][1], self.LENGTH_RATIO)), name="egg", joints=[dict(type="free", damping="0.0005")],
                               obj_type="all", duplicate_collision_geoms=False)

    def setup_references(self, env):
        self.object_body_id = env.sim.model.body_name2id(self.item.root_body)
        self.item_geoms = self._object_geoms(env, self.item)
        self.collision_geom = env.sim.model.geom_name2id(self.item.contact_geoms[0])
        self.dish_geoms = self._object_geoms(env, self.dish)
        self.table_geom = env.sim.model.geom_name2id("table_collision")

    def reset_scene(self, env):
        large = bool(self.rng.integers(2))
        w = float(self.rng.uniform(*self.SIZES[int(large)]))
        self.hidden = {"half_width": w, "large": float(large)}
        self.set_half_width(env, w)
        xy = self.rng.uniform(-0.005, 0.005, size=2)
        self._set_free_pose(env, self.item.joints[0], [START_X + xy[0], EGG_Y + xy[1], TABLE_TOP_Z + self.REST_HEIGHT + 0.001])
        self.broken = False
        self.peak_force = 0.0
        self._reset_gripper(env)
        env.sim.forward()

    def set_half_width(self, env, w: float) -> None:
        """Resize the collision geometry to half-width w (m) across the pads.  The egg's ellipsoid
        (semi-axes: x long, y across the pads, z) is offset by (w - NOMINAL) so that, resting on the
        table, the egg's body (and the drawn nominal mesh) sits at the same height whatever w: its z
        would give w away."""
        self._resize_geom(env, self.collision_geom, [w * self.LENGTH_RATIO, w, w], pos=[0.0, 0.0, w - self.NOMINAL])

    def step_update(self, env):
        f = self._pad_normal(env, self.item_geoms)
        self.peak_force = max(self.peak_force, f)
        if f > self.BREAK_N:
            self.broken = True

    def status(self, env) -> Status:
        if self.broken:
            return Status(failure="broken", done=True)
        pos, _ = self.object_pose(env)
        touching_gripper = np.linalg.norm(env.contact_force(self._gripper_geoms(env), self.item_geoms)) > 1e-6
        if touching_gripper:
            return Status()
        # contacts, not heights: the egg's body height depends on how the offset ellipsoid has rolled
        if np.linalg.norm(env.contact_force(self.item_geoms, self.dish_geoms)) > 1e-6:
            return Status(success=True, done=True)
        on_table = np.linalg.norm(env.contact_force(self.item_geoms, {self.table_geom})) > 1e-6
        if on_table and np.linalg.norm(pos[:2] - np.array([START_X, EGG_Y])) > 0.04:  # landed off the dish
            return Status(failure="dropped", done=True)
        return Status()

    def phases_now(self, env):
        pos, _ = self.object_pose(env)
        rel = env.eef_pos - pos
        closed = self._pads_touch(env, self.item_geoms)
        rest_z = TABLE_TOP_Z + self.REST_HEIGHT  # the body rests at one height whatever w
        return {"reached": bool(np.linalg.norm(rel[:2]) < 0.01 and abs(rel[2]) < 0.015), "closed": closed,
                "lifted": bool(closed and pos[2] > rest_z + self.LIFTED)}


# ----------------------------------------------------------------------------------------------
class SoftGrasp(FragileGrasp):
    """FragileGrasp with a soft cup, where the finger kinematics do not reveal contact and the cup
    survives a chunk.

    On FragileGrasp the 1000 N/m finger servo against a rigid egg stalls the fingers at contact
    (``observation.state`` shows it as plainly as tactile does) and the servo's lag alone presses
    ~4 N into the egg, so the egg breaks 1-2 steps after the pads touch.  Here, as with a real
    stiff, geared gripper closing on a soft object:

    - the object is an upright cylinder (a paper cup) of one height whose radius w is hidden: it
      stands on its flat base, so every cup rests in the same pose and nothing above the table
      differs but the width.  (Round 5's egg lay on its side with its height following its width;
      the palm struck the top of every large egg during the descent and the egg's pose told it.)
    - the cup's wall is compliant where the pads squeeze it (``CONTACT_SOLREF`` on the pads'
      contacts: ~1 kN/m of force per mm closed), so the fingers keep closing while the force builds;
    - the finger drive is stiff and damped (``FINGER_KP``, ``FINGER_DAMPING`` 100x the stock
      Panda's: the same 0.1 s time constant; ``FINGER_FORCE`` so it never saturates), so the
      finger moves smoothly, its speed drops by ~1-2 % at the touch, and its position lag (F / kp)
      says next to nothing about the force;
    - the finger target moves 0.5 mm a step (``grip_speed``), so the force grows ~0.5 N a step
      and crossing BREAK_N takes more than a chunk after the pads first read 1 N;
    - the fingers start pre-shaped at PRESHAPE_Q (just wider than the largest cup), so the slow
      close still fits the episode; the size classes sit 10 mm apart, so a blind squeeze sized
      for a small cup still crushes a large one through the compliance.

    Hidden, success and failures as in FragileGrasp (the half-width; broken / dropped, and
    dropped also when the gripper rises from a cup it never held)."""

    name = "SoftGrasp"
    instruction = "pick up the soft cup gently and place it on the dish"
    horizon = 130
    grip_speed = GRIP_SPEED / 4  # 0.5 mm of finger target per control step
    # a non-backdrivable geared drive: a position servo 100x the stock Panda's (1000 N/m), so the
    # cup's ~1-3 kN/m wall slows the closing finger by ~1-3 % (20x: 15 %, a touch signal in the state)
    FINGER_KP = 100000.0  # N/m per finger
    FINGER_DAMPING = 10000.0  # N s/m per finger joint (stock 100): the stock 0.1 s time constant kp / c
    FINGER_FORCE = 300.0  # N, the actuators' force limit: never reached (the damping takes ~100 N at full speed)
    CONTACT_SOLREF = (0.117, 0.3)  # MuJoCo (timeconst, dampratio) of the pad-cup contacts: compliant
    PRESHAPE_Q = 0.033  # m per finger at reset (the largest cup touches at 0.0305)
    # 10 mm between the classes' middles (FragileGrasp: 8): squeezing a large cup to a small one's
    # grip must crush it through the compliance too
    SIZES = ((0.018, 0.020), (0.028, 0.030))
    HALF_HEIGHT = 0.02  # every cup's; its top (40 mm) stays ~10 mm under the palm at the grasp height
    REST_HEIGHT = HALF_HEIGHT
    DENSITY = 620.0  # kg/m^3: ~0.07 kg at the compiled (largest) size, the egg's mass; the same for every w
    # What a real gripper and pose tracker would report.  The contact's own traces in the exact state
    # (round 6, measured on demonstrations): the closing fingers' sampled speed jitters by ~1e-4 m/s
    # (2 %) against a free close that repeats to 1e-6; the cup tilts by ~5e-4 in quaternion and moves
    # ~3e-5 m.  Noise: the opening 0.1 mm (a finger encoder's resolution), the finger speeds
    # 5e-4 m/s, the cup 0.5 mm and 5e-3 in quaternion (~0.6 deg); the arm's pose stays exact.
    STATE_NOISE = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e-4, 5e-4, 5e-4, 0.0)
    OBJECT_NOISE = (5e-4, 5e-3)

    def _make_item(self):
        return MujocoXMLObject(str(_cup_xml(self.SIZES[1][1], self.HALF_HEIGHT, self.NOMINAL, self.DENSITY)), name="cup",
                               joints=[dict(type="free", damping="0.0005")], obj_type="all", duplicate_collision_geoms=False)

    def set_half_width(self, env, w: float) -> None:
        """The wall's radius: w (m); its height, the foot and the drawn cylinder stay."""
        self._resize_geom(env, self.collision_geom, [w, env.sim.model.geom_size[self.collision_geom][1]])

    def setup_references(self, env):
        super().setup_references(env)
        m = env.sim.model
        self.collision_geom = m.geom_name2id(f"{self.item.naming_prefix}wall")  # the one resized
        for name in env.robot.gripper["right"].actuators:
            a = m.actuator_name2id(name)
            m.actuator_gainprm[a][0] = self.FINGER_KP  # position servo: force = kp (ctrl - q)
            m.actuator_biasprm[a][1] = -self.FINGER_KP
            m.dof_damping[m.jnt_dofadr[m.actuator_trnid[a][0]]] = self.FINGER_DAMPING
            m.actuator_forcerange[a] = (-self.FINGER_FORCE, self.FINGER_FORCE)
        # the compliance is the cup wall's, where the pads squeeze it: on the pads' contacts only (their
        # solref wins the mix).  On the cup's own geom it would also soften the table under its rim,
        # where MuJoCo scales the softness by the contact's effective mass: a wide cup sank 15 mm
        # deeper than a narrow one
        for i in (1, 2):
            pad = m.geom_name2id(f"gripper0_right_finger{i}_pad_collision")
            m.geom_solref[pad] = self.CONTACT_SOLREF
            m.geom_solmix[pad] = 1e3

    def status(self, env) -> Status:
        """FragileGrasp's, and "dropped" when the gripper rose from the cup without it: the stiff
        fingers never brush a cup they close short of, so it stays where it stood."""
        status = super().status(env)
        if status.done or not self.progress.get("reached"):
            return status
        pos, _ = self.object_pose(env)
        rest_z = TABLE_TOP_Z + self.REST_HEIGHT  # the body rests at one height whatever w
        left_behind = pos[2] < rest_z + 0.01 and env.eef_pos[2] > rest_z + 0.05
        if left_behind and np.linalg.norm(env.contact_force(self._gripper_geoms(env), self.item_geoms)) <= 1e-6:
            return Status(failure="dropped", done=True)
        return status

    def _reset_gripper(self, env) -> None:
        """Fingers and their target at +-PRESHAPE_Q (robosuite maps the command c to
        ctrl = centre + FINGER_HALF_RANGE c per finger)."""
        c = (self.PRESHAPE_Q - FINGER_HALF_RANGE) / FINGER_HALF_RANGE
        env.robot.gripper["right"].current_action = np.array([c, -c])
        env.sim.data.qpos[env.robot._ref_gripper_joint_pos_indexes["right"]] = [self.PRESHAPE_Q, -self.PRESHAPE_Q]
        env.sim.data.qvel[env.robot._ref_gripper_joint_vel_indexes["right"]] = 0.0


# ----------------------------------------------------------------------------------------------
class BoardWipe(Task):
    """Wipe five marks off a board with the closed gripper, pressing within a force band.

    Hidden: the board's top height (collision box resized per episode; the drawn box is the
    nominal one).  A mark is wiped when the fingers pass over it (|y - y_mark| < MARK_RADIUS)
    pressing with at least MIN_N on the board; pressing harder than MAX_N fails the episode.
    """

    name = "BoardWipe"
    instruction = "wipe the marks off the board with steady contact"
    horizon = 110
    hidden_names = ("height",)
    HEIGHTS = (0.035, 0.05)  # board thickness range (m), uniform
    NOMINAL = 0.0425  # drawn height, the middle of HEIGHTS
    HALF_XY = (0.08, 0.16)
    MARKS_Y = np.linspace(-0.1, 0.1, 5)
    MARK_RADIUS = 0.02
    MIN_N, MAX_N = 3.0, 40.0  # control-step mean contact force (N)
    phases = ("reached", "touched", "wiped")  # wiped: at least one mark (all of them is success)
    decision_failures = frozenset({"too_much_force", "marks_left"})
    demo_action_noise = 0.0  # z noise while pressing breaks the force band (40 % of noisy attempts failed)
    SUSTAIN = 3  # control steps above MAX_N that fail the episode (a touch-down spike is tolerated)
    # compliant in z only (robosuite's default kp): with kp=1500 the task-space inertia makes the
    # arm ~6e4 N/m stiff in z, so a 1 mm press error would already exceed MAX_N; stiff in x, y so
    # the sweep keeps pace against friction
    osc_kp = (1500.0, 1500.0, 150.0, 300.0, 300.0, 300.0)
    # (critically damped: with delta goals the free-space speed is kp * delta / kd, zeta 0.5 would
    # double the feeling-for-the-board descent but bounces on contact past MAX_N)
    osc_damping = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

    CENTRE_Z = 0.01  # board body centre above the table; boxes grow symmetrically about it

    def build_objects(self, env):
        hx, hy = self.HALF_XY
        # The collision box is compiled at the largest height (MuJoCo builds bounding volumes at
        # compile time, so geoms may only shrink at runtime) and resized about the body centre, so no
        # geom offset has to change at runtime.  The box floating
        # above the table for thin boards does not matter, the board is welded to the world.
        # The visual box is set to the nominal height once, after compiling.
        self.board = BoxObject(name="board", size=[hx, hy, self.HEIGHTS[1] - self.CENTRE_Z], rgba=[0.6, 0.6, 0.55, 1],
                               joints=None, friction=(0.15, 0.005, 0.0001))
        self.board.get_obj().set("pos", f"{START_X} 0 {TABLE_TOP_Z + self.CENTRE_Z}")
        return [self.board]

    def setup_references(self, env):
        self.object_body_id = env.sim.model.body_name2id(self.board.root_body)
        self.board_geoms = self._object_geoms(env, self.board)
        self.collision_geom = next(iter(self.board_geoms))
        self.base_size = np.array(env.sim.model.geom_size[self.collision_geom])
        visual = env.sim.model.geom_name2id(self.board.visual_geoms[0])
        env.sim.model.geom_size[visual] = [*self.HALF_XY, self.NOMINAL - self.CENTRE_Z]

    def reset_scene(self, env):
        h = float(self.rng.uniform(*self.HEIGHTS))
        self.hidden = {"height": h}
        self._resize_geom(env, self.collision_geom, [self.base_size[0], self.base_size[1], h - self.CENTRE_Z])
        self.wiped = np.zeros(len(self.MARKS_Y), dtype=bool)
        self.peak_force = 0.0
        self.too_much = False
        self._force_sum, self._substeps = 0.0, 0
        self._over = 0
        self._last_force = 0.0
        self._reset_gripper(env)
        env.sim.forward()

    def object_pose(self, env):
        """The board as drawn: its nominal top centre (the true top is the hidden variable)."""
        pos = np.array([START_X, 0.0, TABLE_TOP_Z + self.NOMINAL])
        return pos, np.array([0.0, 0.0, 0.0, 1.0])

    def board_force(self, env) -> float:
        return float(np.linalg.norm(env.contact_force(self._gripper_geoms(env), self.board_geoms)))

    def substep_update(self, env):
        self._force_sum += self.board_force(env)
        self._substeps += 1

    def step_update(self, env):
        # mean contact force over the control step: the chattering contact aliases at 20 Hz, and a
        # real wrist F/T reading is low-pass filtered at about that rate too
        f = self._force_sum / max(self._substeps, 1)
        self._force_sum, self._substeps = 0.0, 0
        self.peak_force = max(self.peak_force, f)
        self._last_force = f
        self._over = self._over + 1 if f > self.MAX_N else 0
        if self._over >= self.SUSTAIN:  # pressing too hard, not the touch-down transient
            self.too_much = True
        if f >= self.MIN_N:
            y = env.eef_pos[1]
            self.wiped |= np.abs(self.MARKS_Y - y) < self.MARK_RADIUS

    def status(self, env) -> Status:
        if self.too_much:
            return Status(failure="too_much_force", done=True)
        if self.wiped.all():
            return Status(success=True, done=True)
        if env.eef_pos[1] > self.MARKS_Y[-1] + 0.03:  # swept past the last mark without wiping them all
            return Status(failure="marks_left", done=True)
        return Status()

    def phases_now(self, env):
        # above the board, before the first mark, lower than the clearance height of the highest board
        eef = env.eef_pos
        over_start = abs(eef[0] - START_X) < 0.02 and eef[1] < self.MARKS_Y[0]
        low = eef[2] < TABLE_TOP_Z + self.HEIGHTS[1] + 0.03
        return {"reached": bool(over_start and low), "touched": self._last_force >= self.MIN_N,
                "wiped": bool(self.wiped.any())}


TASKS: dict[str, type[Task]] = {t.name: t for t in (SortByWeight, FragileGrasp, BoardWipe, SoftGrasp)}
