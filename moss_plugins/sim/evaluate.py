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

import inspect
import multiprocessing as mp
from collections import Counter
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from moss_core.experiment.stats import wilson_interval

EVAL_SEED = 1000


def run_episode(env, policy, seed: int, n_action_steps: int = 8, dead: Sequence[str] = (),
                zero: Sequence[str] = (), on_step: Callable[[int, dict, Any], None] | None = None,
                ensemble: int = 1, ensemble_decay: float = 0.01) -> dict[str, Any]:
    """One closed-loop episode -> {"seed", "success", "failure", "failure_kind", "hidden", "steps",
    "progress", "stalled_at", "plans"}.

    Re-plans every ``n_action_steps``; ``ensemble`` > 1 averages the last chunks' predictions for
    each step (temporal ensembling, see moss_plugins.sim.execution).  on_step(step, obs,
    prediction) sees every frame as the env returned it (before any sensor is silenced);
    ``prediction`` is the policy's output at re-planning steps, else None."""
    from moss_plugins.sim.execution import ChunkExecutor

    blank = {f"observation.{m}" for m in (*dead, *zero)}
    for key in blank:
        if key not in env.observation_space.spaces:
            raise KeyError(f"cannot silence '{key}': the env observes {sorted(env.observation_space.spaces)}")
    # frames executed between re-plans still enter the policy's past windows (they hold consecutive
    # frames m_{t-H+1..t}, as in training): via observe(), else MossPolicy.build_batch()
    observe = getattr(policy, "observe", None) or getattr(policy, "build_batch", None)
    executor = ChunkExecutor(n_action_steps, ensemble, ensemble_decay)

    def frame_of(obs):
        frame = {k: (np.zeros_like(v) if k in blank else v) for k, v in obs.items()}
        frame["task"] = env.instruction
        return frame

    obs, info = env.reset(seed=seed)
    if "seed" in inspect.signature(policy.reset).parameters:
        policy.reset(seed=seed)  # its own sampling noise per episode, whatever worker runs it
    else:
        policy.reset()
    steps = plans = 0
    while True:
        prediction = None
        if executor.needs_plan():
            prediction = policy.predict_action(frame_of(obs), dead=tuple(dead))
            executor.add_chunk(prediction.actions)
            plans += 1
        elif observe is not None:
            observe(frame_of(obs), dead=tuple(dead))
        if on_step is not None:
            on_step(steps, obs, prediction)
        obs, _, terminated, truncated, info = env.step(executor.next_action())
        steps += 1
        if terminated or truncated:
            if on_step is not None:
                on_step(steps, obs, None)
            break
    return {**episode_record(env.task, seed, info, steps), "plans": plans}


def episode_record(task, seed: int, info: dict[str, Any], steps: int) -> dict[str, Any]:
    """The JSON record of one finished episode: outcome, failure kind and per-phase progress."""
    from moss_plugins.sim.tasks import failure_kind

    return {"seed": int(seed), "success": bool(info["success"]), "failure": info["failure"],
            "failure_kind": failure_kind(task, info["failure"]), "hidden": info["hidden"], "steps": steps,
            "progress": dict(info["progress"]), "stalled_at": "" if info["success"] else task.stalled_at()}


def summarize(task: str, records: list[dict[str, Any]], **settings: Any) -> dict[str, Any]:
    """Success with its Wilson interval, failure reasons, and (from the records' progress) how many
    episodes reached each phase, failures split into execution / decision (the task's definition),
    and where the execution failures stalled (their first phase not reached)."""
    from moss_plugins.sim.tasks import TASKS, failure_kind

    n = len(records)
    k = sum(r["success"] for r in records)
    lo, hi = wilson_interval(k, n)
    phases = TASKS[task].phases
    failed = [r for r in records if not r["success"]]
    kinds = Counter(failure_kind(TASKS[task], r["failure"]) for r in failed)
    return {
        "task": task,
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "failures": dict(Counter(r["failure"] for r in failed)),
        "failure_kinds": {"execution": kinds["execution"], "decision": kinds["decision"]},
        "execution_failures": sorted(TASKS[task].execution_failures()),
        "decision_failures": sorted(TASKS[task].decision_failures),
        "phases": {p: sum(bool(r.get("progress", {}).get(p)) for r in records) for p in phases},
        "stalled_at": dict(Counter(r.get("stalled_at", "") for r in failed
                                   if failure_kind(TASKS[task], r["failure"]) == "execution")),
        "mean_steps": float(np.mean([r["steps"] for r in records])) if n else 0.0,
        "mean_plans": float(np.mean([r.get("plans", 0) for r in records])) if n else 0.0,  # policy calls per episode
        "settings": settings,
        "per_episode": records,
    }


# -- workers ---------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _load(policy, noise: str | None):
    """A checkpoint path -> MossPolicy; ``noise`` (MossPolicy.NOISE_MODES) overrides its noise mode."""
    if isinstance(policy, str):
        from moss_core.policy import MossPolicy

        policy = MossPolicy.from_checkpoint(policy)
    if noise is not None:
        policy.noise = noise
    return policy


def _worker_init(policy, task: str, modalities: Sequence[str], noise: str | None = None) -> None:
    import torch

    torch.set_num_threads(1)
    policy = _load(policy, noise)
    from moss_plugins.sim.env import MossSimEnv

    _WORKER.update(policy=policy, env=MossSimEnv(task, modalities=modalities))


def _worker_run(args) -> dict[str, Any]:
    seed, n, dead, zero, ensemble, decay = args
    return run_episode(_WORKER["env"], _WORKER["policy"], seed, n, dead, zero, ensemble=ensemble, ensemble_decay=decay)


def evaluate(policy, task: str, episodes: int = 50, seed: int = EVAL_SEED, n_action_steps: int = 8,
             dead: Iterable[str] = (), zero: Iterable[str] = (), modalities: Sequence[str] = (),
             workers: int = 1, on_episode: Callable[[int, dict], None] | None = None, ensemble: int = 1,
             ensemble_decay: float = 0.01, noise: str | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes (seeds seed..seed+episodes-1) -> summary dict (JSON-able).

    ``n_action_steps``, ``ensemble``, ``ensemble_decay``: how chunks are executed
    (moss_plugins.sim.execution); ``noise``: MossPolicy's sampling-noise mode ("call" draws new
    noise at every re-plan, "episode" reuses one x_0 per episode), None keeps the policy's.

    on_episode(i, record) is called as each episode finishes (progress bars)."""
    from moss_plugins.sim.env import make_task

    make_task(task)  # unknown task -> KeyError listing the known ones
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes}")
    if n_action_steps <= 0:
        raise ValueError(f"n_action_steps must be a positive int, got {n_action_steps}")
    from moss_plugins.sim.execution import ChunkExecutor

    ChunkExecutor(n_action_steps, ensemble, ensemble_decay)  # bad settings fail before any episode runs
    if noise is not None and noise not in ("call", "episode"):
        raise ValueError(f"noise must be 'call' or 'episode' (or None: the policy's own), got {noise!r}")
    dead, zero = tuple(dead), tuple(zero)
    jobs = [(seed + i, n_action_steps, dead, zero, ensemble, ensemble_decay) for i in range(episodes)]
    records: list[dict[str, Any]] = []
    if workers <= 1:
        policy = _load(policy, noise)
        from moss_plugins.sim.env import MossSimEnv

        env = MossSimEnv(task, modalities=modalities)
        try:
            for i, job in enumerate(jobs):
                s_, n_, dead_, zero_, ens_, decay_ = job
                records.append(run_episode(env, policy, s_, n_, dead_, zero_, ensemble=ens_, ensemble_decay=decay_))
                if on_episode:
                    on_episode(i, records[-1])
        finally:
            env.close()
    else:
        ctx = mp.get_context("fork")
        with ctx.Pool(workers, initializer=_worker_init, initargs=(policy, task, tuple(modalities), noise)) as pool:
            for i, rec in enumerate(pool.imap(_worker_run, jobs)):
                records.append(rec)
                if on_episode:
                    on_episode(i, rec)
    return summarize(task, records, seed=seed, n_action_steps=n_action_steps, dead=list(dead), zero=list(zero),
                     modalities=list(modalities), ensemble=ensemble, ensemble_decay=ensemble_decay,
                     noise=noise if noise is not None else getattr(policy, "noise", None))
