"""Observability probes on FragileGrasp: scripted grips decided from what a learned policy observes.

They must never read the hidden width (a booby-trapped ``task.hidden`` proves it), their contact
signals read only their own observation key, and bad options are named."""

from __future__ import annotations

import numpy as np
import pytest

from moss_plugins.sim.demonstrators import (CONTACT_SIGNALS, MOVING_SPEED, STALL_SPEED, TOUCH_N, FragileExpert,
                                            make_expert, run_expert)
from moss_plugins.sim.env import MossSimEnv


class UnreadableHidden(dict):
    """task.hidden whose values cannot be read by key: the env's info still copies it (dict(h)
    takes the C fast path), an expert's ``hidden["half_width"]`` raises."""

    def __getitem__(self, key):
        raise AssertionError(f"read task.hidden[{key!r}]")

    def get(self, key, default=None):
        raise AssertionError(f"read task.hidden.get({key!r})")


@pytest.fixture(scope="module")
def fragile_env():
    env = MossSimEnv("FragileGrasp")
    reset_scene = env.task.reset_scene

    def trapped_reset(sim_env):
        reset_scene(sim_env)
        env.task.hidden = UnreadableHidden(env.task.hidden)

    env.task.reset_scene = trapped_reset
    yield env
    env.close()


def test_the_trap_catches_the_privileged_expert(fragile_env):
    """The privileged expert reads the width at its first action: the trap fires (so the probe
    test below can fail)."""
    with pytest.raises(AssertionError, match="half_width"):
        run_expert(fragile_env, seed=0)


@pytest.mark.parametrize("reactive, decide_every", [("proprio", 1), ("tactile", 1), ("tactile", 8)])
def test_probes_never_read_the_hidden_width(fragile_env, reactive, decide_every):
    info = run_expert(fragile_env, seed=0, reactive=reactive, decide_every=decide_every)
    assert info["failure"] != "timeout" and info["steps"] > 20  # a whole episode ran, to its end


def _obs(state=None, tactile=None):
    return {"observation.state": np.zeros(10, np.float32) if state is None else np.asarray(state, np.float32),
            "observation.tactile": np.zeros(30, np.float32) if tactile is None else np.asarray(tactile, np.float32)}


def test_contact_signals_read_their_own_observation_only():
    moving = np.zeros(10)
    moving[9] = 1.0  # last executed command: CLOSE
    moving[7:9] = [-2 * MOVING_SPEED, 2 * MOVING_SPEED]  # both fingers closing fast
    starting = moving.copy()
    starting[7:9] = 0.0  # the first CLOSE step: the overdamped fingers have not started
    stalled = moving.copy()
    stalled[7] = 0.5 * STALL_SPEED
    held = stalled.copy()
    held[9] = 0.0  # holding: slow fingers are no news
    loud = np.full(30, 100.0)  # tactile must not matter to the proprioceptive signal
    stall = CONTACT_SIGNALS["proprio"]()
    assert [stall(_obs(s, loud)) for s in (starting, moving, moving, stalled)] == [False, False, False, True]
    assert not stall(_obs(held)) and not stall(_obs(stalled))  # a new close starts over: not yet moved
    pressed = np.zeros((2, 5, 3))
    pressed[1, :, 1] = 1.5 * TOUCH_N / 5  # one pad, its units' normal axis
    touch = CONTACT_SIGNALS["tactile"]()
    assert not touch(_obs()) and touch(_obs(tactile=pressed.reshape(-1)))
    assert not touch(_obs(stalled, tactile=0.5 * pressed.reshape(-1)))


def test_chunked_probe_decides_only_at_chunk_starts(fragile_env):
    """With decide_every=8 the grip command changes from CLOSE to HOLD only on a step t = 8k."""
    switches = []
    for seed in range(4):
        obs, _ = fragile_env.reset(seed=seed)
        probe = make_expert(fragile_env, reactive="tactile", decide_every=8)
        probe.reset()
        commands = []
        for _ in range(fragile_env.horizon):
            action = probe.act(obs)
            commands.append(float(action[6]))
            obs, _, term, trunc, _ = fragile_env.step(action)
            if term or trunc:
                break
        switches += [t for t in range(1, len(commands)) if commands[t - 1] == 1.0 and commands[t] == 0.0]
    assert switches and all(t % 8 == 0 for t in switches), switches


@pytest.mark.parametrize("kwargs, needle", [
    (dict(reactive="force"), "reactive must be one of"),
    (dict(reactive="tactile", blind=True), "blind=True"),
    (dict(reactive="tactile", decide_every=0), "decide_every must be a positive int"),
    (dict(decide_every=8), "needs reactive="),
])
def test_bad_probe_options_are_named(fragile_env, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        FragileExpert(fragile_env, **kwargs)


def test_probes_exist_only_where_the_expert_has_them():
    env = MossSimEnv("SortByWeight")
    try:
        with pytest.raises(ValueError, match="observability probes.*not 'SortByWeight'"):
            make_expert(env, reactive="tactile")
    finally:
        env.close()
