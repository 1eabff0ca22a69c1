"""Conformance checks for sensor adapters, in a real robosuite episode: the simulator side of
the plugin-author kit (the core side is :func:`moss_core.testing.check_modality`).

    from moss_plugins.sim.testing import check_sensor_adapter
    check_sensor_adapter(my_spec, task="SortByWeight", seed=0)   # one AssertionError naming what is wrong

:func:`check_sensor_adapter` builds the task's robosuite scene, builds the modality's
``robosuite`` adapter on it and drives the adapter exactly as ``MossSimEnv`` does (built with
the robosuite env, ``substep()`` after every physics substep when ``average_substeps`` is set,
``reset()`` after every episode reset, ``read()`` after the reset and after every control
step) while the task's scripted demonstrator runs one episode.  It checks, stopping at the
first problem:

* the adapter builds, has ``dim`` equal to the spec's, and has ``reset``/``read``
  (and ``substep`` when ``average_substeps``; a ``substep`` the env would never call is named);
* every reading is ``np.ndarray [dim]`` of dtype float32 and finite; with a ``spec.range``
  (the device's saturation, where the env clips readings), no channel sits beyond it in more
  than a quarter of the episode's frames (a unit slip or a range that is too tight);
* the reading reacts to contact or approach: it is not all zeros while the gripper touches
  something, and it differs between free-motion frames and contact frames;
* the reset contract: after more control steps that were never read (the adapter's
  substep accumulator holds stale samples) and an episode reset, ``reset()`` leaves the
  adapter reading exactly what a freshly built adapter reads, frame for frame.

:func:`run_demonstration` (one demonstrator episode with per-frame contact flags) and
:func:`sim_env` (an env whose modalities may be specs not installed as entry points) are the
helpers behind the pytest fixtures in :mod:`moss_plugins.pytest_fixtures`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from moss_core.registry import REGISTRY
from moss_core.specs import ModalitySpec, SpecError
from moss_core.testing import reading_bounds

# Where the simulator pieces live today; kept in one place so a move retargets one block.
from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.demonstrators import make_expert as make_demonstrator
from moss_plugins.sim.sensors.adapter import SensorAdapter

FAMILY = "robosuite"
RUNTIME_PACKAGE = "moss-testing"  # registry package name for specs registered for a test only
MIN_FRAMES = 3  # free-motion and contact frames each needed to judge a reaction
UNREAD_STEPS = 3  # control steps left unread before the reset check
RESET_FRAMES = 6  # frames compared against a freshly built adapter after the reset
MAX_SATURATED_SHARE = 0.25  # a channel beyond spec.range in more of the episode's frames is misscaled


@dataclass
class DemoEpisode:
    """One scripted-demonstrator episode.

    observations: T+1 observation dicts (after the reset, then after each control step).
    actions:      T actions [7], ``actions[t]`` taken between ``observations[t]`` and ``[t+1]``.
    contact:      [T+1] bool, the gripper touches something outside the robot in that frame.
    info:         the env's last info dict (``success``, ``failure``, ``hidden``, ...).
    """

    task: str
    seed: int
    observations: list[dict] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    contact: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    info: dict = field(default_factory=dict)

    def readings(self, modality: str) -> np.ndarray:
        """[T+1, d] the env's readings of ``observation.<modality>``."""
        return np.stack([obs[f"observation.{modality}"] for obs in self.observations])


class GripperContact:
    """Whether the gripper touches anything that is not part of the robot (the task object,
    the board, the table), from MuJoCo's contact list of the current state."""

    def __init__(self, sim_env) -> None:
        m = sim_env.sim.model
        robot = sim_env.robots[0]
        gripper_prefix = robot.gripper["right"].naming_prefix
        robot_prefix = robot.robot_model.naming_prefix
        bodies = [m.body_id2name(int(m.geom_bodyid[g])) or "" for g in range(m.ngeom)]
        self.sim = sim_env.sim
        self.gripper = {g for g, b in enumerate(bodies) if b.startswith(gripper_prefix)}
        self.robot = self.gripper | {g for g, b in enumerate(bodies) if b.startswith(robot_prefix)}

    def __call__(self) -> bool:
        d = self.sim.data
        for i in range(d.ncon):
            a, b = int(d.contact[i].geom1), int(d.contact[i].geom2)
            if (a in self.gripper and b not in self.robot) or (b in self.gripper and a not in self.robot):
                return True
        return False


def run_demonstration(env: MossSimEnv, seed: int, max_steps: int | None = None,
                      on_reset: Callable[[], None] | None = None,
                      on_step: Callable[[], None] | None = None) -> DemoEpisode:
    """One episode of the task's scripted demonstrator in ``env`` (reset with ``seed``).

    on_reset() runs right after the env's reset, on_step() after every control step; both
    see the robosuite env as ``env.sim_env`` (that is where a sensor adapter reads).
    """
    contact = GripperContact(env.sim_env)
    obs, info = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    demonstrator = make_demonstrator(env, seed=[seed, 7919])
    demonstrator.reset()
    episode = DemoEpisode(task=env.task_name, seed=seed, observations=[obs], info=info)
    flags = [contact()]
    for _ in range(env.horizon if max_steps is None else max_steps):
        action = demonstrator.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        if on_step is not None:
            on_step()
        episode.actions.append(action)
        episode.observations.append(obs)
        flags.append(contact())
        if terminated or truncated:
            break
    episode.contact, episode.info = np.array(flags), info
    return episode


@contextlib.contextmanager
def sim_env(task: str = "SortByWeight", modalities: Sequence[str | ModalitySpec] = (), **kwargs) -> Iterator[MossSimEnv]:
    """A ``MossSimEnv`` for ``task`` observing the embodiment's modalities plus ``modalities``.

    A modality given as a spec that the registry does not hold (a plugin under test, not
    installed) is registered for the env's lifetime only.
    """
    names, added = [], []
    for modality in modalities:
        if isinstance(modality, ModalitySpec):
            if modality.name not in REGISTRY.names("modalities"):
                REGISTRY.register("modalities", modality.name, modality, package=RUNTIME_PACKAGE)
                added.append(modality.name)
            elif REGISTRY.get("modalities", modality.name) is not modality:
                package = REGISTRY.entry("modalities", modality.name).package
                raise AssertionError(
                    f"modality '{modality.name}': another spec of that name is registered (package {package}); "
                    "pass the registered spec or its name"
                )
            names.append(modality.name)
        else:
            names.append(modality)
    try:
        env = MossSimEnv(task, modalities=names, **kwargs)
        try:
            yield env
        finally:
            env.close()
    finally:
        for name in added:
            REGISTRY.unregister("modalities", name)


# -- the adapter check ---------------------------------------------------------------------
def check_sensor_adapter(spec: ModalitySpec | str, task: str = "SortByWeight", seed: int = 0) -> None:
    """Raise one ``AssertionError`` naming the modality, what is wrong, and expected vs got.

    spec: a ``ModalitySpec`` (installed or not) or the name of a registered one.
    task, seed: the demonstrator episode the adapter is read in (its gripper must touch
          something: every built-in task's demonstrator grasps or presses).
    """
    if isinstance(spec, str):
        spec = REGISTRY.get("modalities", spec)
    if not isinstance(spec, ModalitySpec):
        raise AssertionError(f"check_sensor_adapter expects a ModalitySpec or a modality name, got {type(spec).__name__}")
    who = f"modality '{spec.name}'"
    try:
        factory = spec.sensor_adapter(FAMILY)
    except SpecError as exc:  # names the modality and the families it has adapters for
        raise AssertionError(str(exc)) from None
    except Exception as exc:
        raise AssertionError(
            f"{who}: importing its {FAMILY} adapter '{spec.sensors[FAMILY]}' raised {type(exc).__name__}: {exc}"
        ) from exc
    bounds = reading_bounds(spec)
    with sim_env(task) as env:
        _check_in_episode(spec, who, factory, bounds, env, seed)


class _Probe:
    """The adapter under test, driven as MossSimEnv drives its adapters; keeps every reading."""

    def __init__(self, factory, env: MossSimEnv, spec: ModalitySpec, who: str, bounds) -> None:
        self.spec, self.who, self.bounds = spec, who, bounds
        self.sim_env = env.sim_env
        name = getattr(factory, "__qualname__", repr(factory))
        try:
            self.adapter = factory(self.sim_env)
        except Exception as exc:
            raise AssertionError(f"{who}: building its adapter {name}(env) raised {type(exc).__name__}: {exc}") from exc
        self.label = f"{who}: adapter {type(self.adapter).__name__}"
        self._check_members()
        self.hooked = bool(getattr(self.adapter, "average_substeps", False))
        if self.hooked:
            self.sim_env.substep_hooks.append(self.substep)
        self.readings: list[np.ndarray] = []

    def _check_members(self) -> None:
        adapter, label = self.adapter, self.label
        dim = getattr(adapter, "dim", None)
        if dim != self.spec.dim:
            raise AssertionError(f"{label} has dim {dim!r}, the modality spec declares dim {self.spec.dim}")
        for member in ("reset", "read"):
            if not callable(getattr(adapter, member, None)):
                raise AssertionError(f"{label} has no {member}() method (an adapter needs dim, reset() and read())")
        averages = bool(getattr(adapter, "average_substeps", False))
        if averages and not callable(getattr(adapter, "substep", None)):
            raise AssertionError(f"{label} sets average_substeps but has no substep() method")
        overrides = isinstance(adapter, SensorAdapter) and type(adapter).substep is not SensorAdapter.substep
        if overrides and not averages:
            raise AssertionError(
                f"{label} overrides substep() but average_substeps is False, so the env never calls it; "
                "set average_substeps = True"
            )

    def close(self) -> None:
        if self.hooked and self.substep in self.sim_env.substep_hooks:
            self.sim_env.substep_hooks.remove(self.substep)

    def substep(self) -> None:
        self._call("substep")

    def reset(self) -> None:
        self._call("reset")

    def read(self, keep: bool = True) -> np.ndarray:
        value = self._call("read")
        frame = len(self.readings)
        if not isinstance(value, np.ndarray):
            raise AssertionError(f"{self.label}: read() returned {type(value).__name__} at frame {frame}, expected np.ndarray")
        if value.shape != (self.spec.dim,):
            raise AssertionError(
                f"{self.label}: read() returned shape {value.shape} at frame {frame}, expected ({self.spec.dim},) (dim)"
            )
        if value.dtype != np.float32:
            raise AssertionError(f"{self.label}: read() returned dtype {value.dtype} at frame {frame}, expected float32")
        bad = np.flatnonzero(~np.isfinite(value))
        if bad.size:
            raise AssertionError(
                f"{self.label}: read() is not finite at frame {frame}: {self._channel(int(bad[0]))} = {value[bad[0]]}"
            )
        if keep:
            self.readings.append(value.copy())
        return value

    def _channel(self, c: int) -> str:
        names = self.spec.channel_names
        return f"channel {c} ({names[c]})" if names else f"channel {c}"

    def _call(self, member: str):
        try:
            return getattr(self.adapter, member)()
        except AssertionError:
            raise
        except Exception as exc:
            raise AssertionError(f"{self.label}: {member}() raised {type(exc).__name__}: {exc}") from exc


def _check_in_episode(spec: ModalitySpec, who: str, factory, bounds, env: MossSimEnv, seed: int) -> None:
    probe = _Probe(factory, env, spec, who, bounds)
    try:
        def on_reset() -> None:
            probe.reset()  # MossSimEnv resets its adapters after the robosuite reset, then reads
            probe.read()

        episode = run_demonstration(env, seed, on_reset=on_reset, on_step=probe.read)
        _check_saturation(probe, episode)
        _check_reaction(probe, episode)
        _check_reset_contract(probe, factory, env, seed, spec, who)
    finally:
        probe.close()


def _check_saturation(probe: _Probe, episode: DemoEpisode) -> None:
    """The env clips readings to ``spec.range``; an adapter whose readings sit beyond it most of the
    time (a unit slip, mN for N, or a range that is too tight) would hand the policy a constant."""
    if probe.bounds is None:
        return
    low, high = probe.bounds
    readings = np.stack(probe.readings)  # [T+1, d]
    share = ((readings < low) | (readings > high)).mean(axis=0)  # [d]
    c = int(np.argmax(share))
    if share[c] > MAX_SATURATED_SHARE:
        peak = float(readings[np.argmax(np.abs(readings[:, c])), c])
        units = f" {probe.spec.units}" if probe.spec.units else ""
        raise AssertionError(
            f"{probe.label}: {probe._channel(c)} is beyond spec.range [{low[c]:g}, {high[c]:g}] in {share[c]:.0%} of the "
            f"frames of the {episode.task} demonstrator episode (seed {episode.seed}; peak {peak:g}{units}); at most "
            f"{MAX_SATURATED_SHARE:.0%} may saturate: check the reading's units or the range"
        )


def _check_reaction(probe: _Probe, episode: DemoEpisode) -> None:
    readings = np.stack(probe.readings)  # [T+1, d], frame-aligned with episode.contact
    touching = episode.contact
    where = f"the {episode.task} demonstrator episode (seed {episode.seed})"
    if touching.sum() < MIN_FRAMES or (~touching).sum() < MIN_FRAMES:
        raise AssertionError(
            f"{probe.who}: {where} has {int(touching.sum())} contact and {int((~touching).sum())} free-motion frames; "
            f"the reaction check needs {MIN_FRAMES} of each: pick another task or seed"
        )
    contact, free = readings[touching], readings[~touching]
    if not np.any(contact):
        raise AssertionError(
            f"{probe.label} reads all zeros on contact: every channel is 0 in all {len(contact)} frames where the "
            f"gripper touches the scene in {where}"
        )
    change = np.abs(contact.mean(axis=0) - free.mean(axis=0))
    scale = max(1.0, float(np.abs(readings).max()))
    if change.max() <= 1e-6 * scale:
        raise AssertionError(
            f"{probe.label} does not react to contact or approach: its mean reading is the same in the "
            f"{len(free)} free-motion and the {len(contact)} contact frames of {where}"
        )


def _check_reset_contract(probe: _Probe, factory, env: MossSimEnv, seed: int, spec: ModalitySpec, who: str) -> None:
    """Steps nobody reads, a reset, then frame for frame: used adapter == freshly built adapter."""
    for _ in range(UNREAD_STEPS):  # substep() accumulates; nothing reads it
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    fresh = None

    def on_reset() -> None:
        nonlocal fresh
        probe.reset()
        fresh = _Probe(factory, env, spec, who, None)
        fresh.reset()
        compare()

    def compare() -> None:
        used, new = probe.read(keep=False), fresh.read(keep=False)
        if not np.allclose(used, new, rtol=1e-5, atol=1e-6):
            c = int(np.argmax(np.abs(used - new)))
            frame = len(fresh.readings)
            fresh.readings.append(new)
            raise AssertionError(
                f"{probe.label}: reset() does not restore a fresh adapter's state: {frame} frame(s) after an episode "
                f"reset it reads {used[c]:g} on {probe._channel(c)} where a freshly built adapter reads {new[c]:g} "
                "(reset() must drop what substep() accumulated and any filter state)"
            )
        fresh.readings.append(new)

    try:
        run_demonstration(env, seed, max_steps=RESET_FRAMES, on_reset=on_reset, on_step=compare)
    finally:
        if fresh is not None:
            fresh.close()


__all__ = ["DemoEpisode", "GripperContact", "check_sensor_adapter", "run_demonstration", "sim_env"]
