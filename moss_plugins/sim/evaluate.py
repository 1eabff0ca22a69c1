"""Closed-loop evaluation of a policy on a sim task, with action chunking.

    from moss_plugins.sim.evaluate import evaluate
    res = evaluate(policy, "SortByWeight", episodes=50, seed=1000, n_action_steps=8, dead=("torque",))
    res["success_rate"], res["ci95"], res["failures"]

``policy`` follows MossPolicy's interface: ``reset()`` at episode start and
``predict_action(obs, dead=...) -> out`` with ``out.actions [H, A]``; the first
``n_action_steps`` actions of each chunk are executed, then it re-plans.  The frames seen while
a chunk executes are passed to ``policy.observe(obs, dead=...)`` (or MossPolicy's
``build_batch``) when it has one, so its past sensor windows stay consecutive.  ``obs`` is the env's
observation dict plus ``"task"`` (the instruction string).  ``dead`` marks sensors as failed
(their stream is masked out and their reading zeroed); ``zero`` only zeroes the reading
(the model still believes the sensor works).

Evaluation seeds start at ``seed`` (default 1000) so they never repeat the collection seeds (0..).
With ``workers > 1`` episodes run in forked processes; pass a checkpoint path (str) as the policy
to have each worker load its own copy.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from moss_plugins.sim.experiment.stats import wilson_interval

EVAL_SEED = 1000


def run_episode(env, policy, seed: int, n_action_steps: int = 8, dead: Sequence[str] = (),
                zero: Sequence[str] = (), on_step: Callable[[int, dict, Any], None] | None = None) -> dict[str, Any]:
    """One closed-loop episode -> {"seed", "success", "failure", "hidden", "steps"}.

    on_step(step, obs, prediction) sees every frame as the env returned it (before any sensor
    is silenced); ``prediction`` is the policy's output at re-planning steps, else None."""
    blank = {f"observation.{m}" for m in (*dead, *zero)}
    for key in blank:
        if key not in env.observation_space.spaces:
            raise KeyError(f"cannot silence '{key}': the env observes {sorted(env.observation_space.spaces)}")
    # frames executed between re-plans still enter the policy's past windows (they hold consecutive
    # frames m_{t-H+1..t}, as in training): via observe(), else MossPolicy.build_batch()
    observe = getattr(policy, "observe", None) or getattr(policy, "build_batch", None)

    def frame_of(obs):
        frame = {k: (np.zeros_like(v) if k in blank else v) for k, v in obs.items()}
        frame["task"] = env.instruction
        return frame

    obs, info = env.reset(seed=seed)
    policy.reset()
    steps, done = 0, False
    while not done:
        out = policy.predict_action(frame_of(obs), dead=tuple(dead))
        if on_step is not None:
            on_step(steps, obs, out)
        chunk = np.asarray(out.actions)
        n = min(max(1, n_action_steps), len(chunk))
        for j, action in enumerate(chunk[:n]):
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
            if (done or j < n - 1) and on_step is not None:
                on_step(steps, obs, None)
            if done:
                break
            if j < n - 1 and observe is not None:
                observe(frame_of(obs), dead=tuple(dead))
    return {"seed": int(seed), "success": bool(info["success"]), "failure": info["failure"],
            "hidden": info["hidden"], "steps": steps}


def summarize(task: str, records: list[dict[str, Any]], **settings: Any) -> dict[str, Any]:
    n = len(records)
    k = sum(r["success"] for r in records)
    lo, hi = wilson_interval(k, n)
    return {
        "task": task,
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "failures": dict(Counter(r["failure"] for r in records if not r["success"])),
        "mean_steps": float(np.mean([r["steps"] for r in records])) if n else 0.0,
        "settings": settings,
        "per_episode": records,
    }


# -- workers ---------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(policy, task: str, modalities: Sequence[str]) -> None:
    import torch

    torch.set_num_threads(1)
    if isinstance(policy, str):
        from moss_core.policy import MossPolicy

        policy = MossPolicy.from_checkpoint(policy)
    from moss_plugins.sim.env import MossSimEnv

    _WORKER.update(policy=policy, env=MossSimEnv(task, modalities=modalities))


def _worker_run(args) -> dict[str, Any]:
    seed, n, dead, zero = args
    return run_episode(_WORKER["env"], _WORKER["policy"], seed, n, dead, zero)


def evaluate(policy, task: str, episodes: int = 50, seed: int = EVAL_SEED, n_action_steps: int = 8,
             dead: Iterable[str] = (), zero: Iterable[str] = (), modalities: Sequence[str] = (),
             workers: int = 1, on_episode: Callable[[int, dict], None] | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes (seeds seed..seed+episodes-1) -> summary dict (JSON-able).

    on_episode(i, record) is called as each episode finishes (progress bars)."""
    from moss_plugins.sim.env import make_task

    make_task(task)  # unknown task -> KeyError listing the known ones
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes}")
    if n_action_steps <= 0:
        raise ValueError(f"n_action_steps must be a positive int, got {n_action_steps}")
    dead, zero = tuple(dead), tuple(zero)
    jobs = [(seed + i, n_action_steps, dead, zero) for i in range(episodes)]
    records: list[dict[str, Any]] = []
    if workers <= 1:
        if isinstance(policy, str):
            from moss_core.policy import MossPolicy

            policy = MossPolicy.from_checkpoint(policy)
        from moss_plugins.sim.env import MossSimEnv

        env = MossSimEnv(task, modalities=modalities)
        try:
            for i, job in enumerate(jobs):
                records.append(run_episode(env, policy, *job))
                if on_episode:
                    on_episode(i, records[-1])
        finally:
            env.close()
    else:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers, initializer=_worker_init, initargs=(policy, task, tuple(modalities))) as pool:
            for i, rec in enumerate(pool.imap(_worker_run, jobs)):
                records.append(rec)
                if on_episode:
                    on_episode(i, rec)
    return summarize(task, records, seed=seed, n_action_steps=n_action_steps, dead=list(dead), zero=list(zero),
                     modalities=list(modalities))
