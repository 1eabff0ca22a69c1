"""Chunk execution (receding horizon, temporal ensembling), per-phase progress and the
execution / decision split of failure reasons.  Fast: no training."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from moss_plugins.sim.env import MossSimEnv
from moss_plugins.sim.evaluate import episode_record, run_episode, summarize
from moss_plugins.sim.execution import ChunkExecutor
from moss_plugins.sim.demonstrators import make_expert, run_expert
from moss_plugins.sim.tasks import FAILURES, TASKS, failure_kind


def _execute(executor: ChunkExecutor, chunks_at, steps: int) -> tuple[np.ndarray, list[int]]:
    """Drive an executor for ``steps`` steps; chunks_at(t) is the chunk predicted at step t."""
    executor.reset()
    out, plans = [], []
    for t in range(steps):
        if executor.needs_plan():
            executor.add_chunk(chunks_at(t))
            plans.append(t)
        out.append(executor.next_action())
    return np.stack(out), plans


@pytest.mark.parametrize("n", [1, 3, 8, 16, 40])
def test_one_member_ensemble_is_plain_chunk_execution(n):
    rng = np.random.default_rng(n)
    H, steps = 16, 50
    table = {t: rng.normal(size=(H, 7)).astype(np.float32) for t in range(steps)}
    got, plans = _execute(ChunkExecutor(n, ensemble=1), table.__getitem__, steps)
    step = min(n, H)  # a chunk shorter than n_action_steps is executed whole, then re-planned
    assert plans == list(range(0, steps, step))
    expected = np.concatenate([table[t][:step] for t in plans])[:steps]
    assert np.array_equal(got, expected)


def test_ensemble_of_agreeing_chunks_executes_the_shared_trajectory():
    """Every chunk predicts the same absolute-time trajectory: averaging them changes nothing."""
    rng = np.random.default_rng(0)
    H, steps = 10, 30
    trajectory = rng.normal(size=(steps + H, 7)).astype(np.float32)
    got, plans = _execute(ChunkExecutor(1, ensemble=5, decay=0.3), lambda t: trajectory[t:t + H], steps)
    assert plans == list(range(steps))  # one policy call per step
    assert np.allclose(got, trajectory[:steps], atol=1e-6)


def test_ensemble_averages_overlapping_predictions_with_act_weights():
    """Two chunks disagree by a constant: the executed action is their exp(-decay * i) weighted mean,
    i = 0 for the older one; decay 0 is the plain mean and a large decay follows the newest."""
    H = 6

    def chunks(t):
        return np.full((H, 7), float(t), dtype=np.float32)  # the chunk from step t predicts value t

    for decay in (0.0, 0.5, 5.0):
        got, _ = _execute(ChunkExecutor(1, ensemble=2, decay=decay), chunks, 4)
        w_old, w_new = 1.0, np.exp(-decay)
        for t in range(1, 4):  # chunks from t-1 (older) and t cover step t
            expected = (w_old * (t - 1) + w_new * t) / (w_old + w_new)
            assert np.allclose(got[t], expected, atol=1e-6), (decay, t)


@pytest.mark.parametrize("kwargs, message", [({"n_action_steps": 0}, "n_action_steps"),
                                             ({"ensemble": 0}, "ensemble"), ({"decay": -1.0}, "decay")])
def test_bad_execution_settings_name_the_setting(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ChunkExecutor(**kwargs)


# -- failure classification -------------------------------------------------------------------
def test_every_failure_reason_is_execution_or_decision_once_per_task():
    for name, task in TASKS.items():
        execution, decision = task.execution_failures(), task.decision_failures
        assert decision and not (execution & decision), name
        assert execution | decision == set(FAILURES) - {""}, name
        assert "timeout" in execution, name  # running out of time never is the hidden decision
        assert failure_kind(task, "") == ""
        for f in execution:
            assert failure_kind(task, f) == "execution"
        for f in decision:
            assert failure_kind(task, f) == "decision"
    assert failure_kind(TASKS["SortByWeight"], "dropped") == "execution"
    assert failure_kind(TASKS["SortByWeight"], "wrong_side") == "decision"


@pytest.mark.slow  # robosuite episodes
def test_what_the_blind_expert_fails_by_is_the_decision():
    """The blind twin executes the privileged script and only guesses the hidden value, so each of
    its failures must be classified as the hidden decision."""
    seen = 0
    for name in ("SortByWeight", "FragileGrasp"):
        env = MossSimEnv(name)
        try:
            for seed in range(6):
                info = run_expert(env, seed=seed, blind=True)
                if not info["success"]:
                    seen += 1
                    assert failure_kind(env.task, info["failure"]) == "decision", (name, seed, info["failure"])
        finally:
            env.close()
    assert seen > 0  # the blind expert did fail somewhere, so the check checked something


# -- per-phase progress ----------------------------------------------------------------------
class StallingPolicy:
    """Follows the privileged expert until ``phase`` is reached, then stops making progress (holds
    still, gripper held; on the board it backs off 2 cm, since pressing still would build up force):
    the episode must time out having stalled at the phase after it."""

    def __init__(self, env, phase):
        self.env, self.phase = env, phase

    def reset(self):
        self.expert = make_expert(self.env)
        self.expert.reset()
        self.stop_z = None

    def predict_action(self, obs, dead=()):
        a = self.expert.act(obs)
        if self.env.task.progress[self.phase]:
            z = self.env.sim_env.eef_pos[2]
            self.stop_z = z if self.stop_z is None else self.stop_z
            a = np.zeros(7, dtype=np.float32)
            if self.env.task_name == "BoardWipe":
                a[2] = np.clip((self.stop_z + 0.02 - z) / 0.03, -1, 1)
        return SimpleNamespace(actions=a[None], futures={}, attention=None)


@pytest.mark.slow  # robosuite episodes
@pytest.mark.parametrize("name", sorted(TASKS))
def test_progress_latches_phases_in_order_and_says_where_a_timeout_stalled(name):
    env = MossSimEnv(name)
    try:
        task = env.task
        info = run_expert(env, seed=0)
        expert = episode_record(task, 0, info, info["steps"])
        assert expert["success"] and all(expert["progress"][p] for p in task.phases), expert["progress"]
        assert list(expert["progress"]) == list(task.phases) and expert["stalled_at"] == ""
        stop = task.phases[1]
        stalled = run_episode(env, StallingPolicy(env, stop), seed=0, n_action_steps=1)
        assert stalled["failure"] == "timeout" and stalled["failure_kind"] == "execution"
        assert stalled["steps"] == env.horizon
        assert stalled["progress"][task.phases[0]] and stalled["progress"][stop]
        assert not any(stalled["progress"][p] for p in task.phases[2:])
        assert stalled["stalled_at"] == task.phases[2]
        summary = summarize(name, [expert, stalled])
        assert summary["phases"] == {p: (2 if i < 2 else 1) for i, p in enumerate(task.phases)}
        assert summary["failure_kinds"] == {"execution": 1, "decision": 0}
        assert summary["stalled_at"] == {task.phases[2]: 1}
    finally:
        env.close()


@pytest.mark.slow  # robosuite episodes
def test_gripper_commands_inside_the_dead_band_hold():
    """A learned policy's "hold" is never an exact 0: commands inside the dead band keep the
    fingers' target where it is, commands past it close or open."""
    from moss_plugins.sim.scene import GRIP_DEADBAND

    env = MossSimEnv("SortByWeight")
    try:
        env.reset(seed=0)
        gripper = env.sim_env.robot.gripper["right"]

        def target_after(command):
            before = np.array(gripper.current_action)
            env.step(np.r_[np.zeros(6), command].astype(np.float32))
            return before, np.array(gripper.current_action)

        before, after = target_after(1.0)
        assert not np.allclose(before, after)  # closing moves the target
        for command in (0.3 * GRIP_DEADBAND, -0.9 * GRIP_DEADBAND, 0.0):
            before, after = target_after(command)
            assert np.array_equal(before, after), command
        before, after = target_after(-1.5 * GRIP_DEADBAND)
        assert not np.allclose(before, after)
    finally:
        env.close()


def test_inpainting_executor_hands_the_policy_the_committed_actions():
    """With inpaint=k, each re-plan's committed() is the next k actions the last chunk planned, and
    an inpainting policy (its chunk starts with them) executes every committed action as planned."""
    H, n, k, steps = 8, 3, 2, 40
    rng = np.random.default_rng(3)
    executor = ChunkExecutor(n, inpaint=k)
    executor.reset()
    assert executor.committed() is None  # nothing planned yet
    executed, planned_for = [], {}
    for t in range(steps):
        if executor.needs_plan():
            prefix = executor.committed()
            if t == 0:
                assert prefix is None
            else:
                assert prefix.shape == (k, 7)
                assert np.array_equal(prefix, np.stack([planned_for[t + i] for i in range(k)]))
            fresh = rng.normal(size=(H, 7)).astype(np.float32)
            chunk = fresh if prefix is None else np.concatenate([prefix, fresh[len(prefix):]])
            executor.add_chunk(chunk)
            planned_for.update({t + i: chunk[i] for i in range(H)})
        executed.append(executor.next_action())
        assert np.array_equal(executed[-1], planned_for[t])
    assert ChunkExecutor(n).committed() is None  # no inpainting: no prefix


def test_inpainting_settings_are_checked():
    with pytest.raises(ValueError, match="inpaint must be an int >= 0"):
        ChunkExecutor(2, inpaint=-1)
    with pytest.raises(ValueError, match="inpaint=2 needs ensemble=1"):
        ChunkExecutor(1, ensemble=4, inpaint=2)

