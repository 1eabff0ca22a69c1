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
``policy`` may be a checkpoint path: it is loaded (and so validated) once, in this process.  With
``workers > 1`` episodes run in forked ``ProcessPoolExecutor`` workers that inherit the loaded
policy; a worker that dies stops the evaluation at once (EvalWorkerError).  The env's sensors
follow the policy's checkpoint (its embodiment and streams); a stream the sim cannot provide
(no robosuite adapter) is named before any episode runs.
"""

from __future__ import annotations

import inspect
import multiprocessing as mp
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from moss_plugins.sim.experiment.stats import wilson_interval

EVAL_SEED = 1000


def run_episode(env, policy, seed: int, n_action_steps: int = 8, dead: Sequence[str] = (),
                zero: Sequence[str] = (), on_step: Callable[[int, dict, Any], None] | None = None,
                ensemble: int = 1, ensemble_decay: float = 0.01, inpaint: int = 0) -> dict[str, Any]:
    """One closed-loop episode -> {"seed", "success", "failure", "failure_kind", "hidden", "steps",
    "progress", "stalled_at", "plans"}.

    Re-plans every ``n_action_steps``; ``ensemble`` > 1 averages the last chunks' predictions for
    each step (temporal ensembling, see moss_plugins.sim.execution); ``inpaint`` > 0 keeps that many
    committed actions of the last chunk at each re-plan and has the policy inpaint the new chunk
    from them (real-time chunking; ``policy.predict_action(obs, dead=, prefix=)``).  on_step(step, obs,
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
    executor = ChunkExecutor(n_action_steps, ensemble, ensemble_decay, inpaint)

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
            committed = executor.committed()
            extra = {} if committed is None else {"prefix": committed}
            prediction = policy.predict_action(frame_of(obs), dead=tuple(dead), **extra)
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


class EvalWorkerError(RuntimeError):
    """An evaluation worker process died (killed, out of memory, a crash in native code)."""


def _load(policy, noise: str | None = None, num_steps: int | None = None):
    """A checkpoint path -> MossPolicy; ``noise`` (MossPolicy.NOISE_MODES) overrides its noise
    mode, ``num_steps`` its flow integration steps per call."""
    if isinstance(policy, (str, Path)):
        from moss_core.policy import MossPolicy

        policy = MossPolicy.from_checkpoint(policy)
    if noise is not None:
        policy.noise = noise
    if num_steps is not None:
        policy.num_steps = num_steps
    return policy


def integration_steps(policy) -> int | None:
    """The flow integration steps a policy's calls use: its own ``num_steps``, else its
    expert's ``num_inference_steps`` (None for a stand-in without a model)."""
    steps, model = getattr(policy, "num_steps", None), getattr(policy, "model", None)
    if steps is None and model is not None:
        steps = model.expert.config.num_inference_steps
    return steps


def _worker_init(policy, task: str, env_kwargs: dict, execution: dict | None = None) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["execution"] = dict(execution or {})
    from moss_plugins.sim.env import MossSimEnv

    _WORKER.update(policy=_load(policy), env=MossSimEnv(task, **env_kwargs))


def _worker_run(args) -> dict[str, Any]:
    return run_episode(_WORKER["env"], _WORKER["policy"], *args, **_WORKER.get("execution", {}))


def check_env_sensors(task: str, env_kwargs: dict) -> None:
    """Fail before any episode when the env cannot provide what the policy needs: an unknown
    modality, one without a robosuite adapter, an adapter that does not import, a non-sim embodiment."""
    from moss_plugins.sim.env import resolve_modalities
    from moss_plugins.sim.sensors.adapter import SensorAdapterError, describe

    for name, spec in resolve_modalities(env_kwargs.get("modalities", ()), env_kwargs.get("embodiment", "robosuite_panda")).items():
        if "robosuite" not in spec.sensors:
            raise SensorAdapterError(f"the policy needs {describe(name)}, which the sim cannot provide: its spec names "
                                     f"no 'robosuite' sensor adapter (sensors={{{', '.join(sorted(spec.sensors))}}})")
        try:
            spec.sensor_adapter("robosuite")
        except Exception as exc:
            raise SensorAdapterError(f"the policy needs {describe(name)}, whose adapter does not import: "
                                     f"{type(exc).__name__}: {exc}") from None


def evaluate(policy, task: str, episodes: int = 50, seed: int = EVAL_SEED, n_action_steps: int = 8,
             dead: Iterable[str] = (), zero: Iterable[str] = (), modalities: Sequence[str] = (),
             workers: int = 1, on_episode: Callable[[int, dict], None] | None = None,
             rerun: str | Path | None = None, torch_threads: int | None = 1, ensemble: int = 1,
             ensemble_decay: float = 0.01, noise: str | None = None, inpaint: int = 0,
             num_steps: int | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes (seeds seed..seed+episodes-1) -> summary dict (JSON-able).

    policy:    a MossPolicy-like object, or a checkpoint path (loaded here first, so a broken
               checkpoint fails at once; with ``workers > 1`` each forked worker loads its own copy).
    modalities: extra sensors; the env always carries the policy's embodiment and streams.
    rerun:     record the first episode (seed ``seed``) to this .rrd while it is evaluated; its
               result counts like any other.
    torch_threads: intra-op threads while evaluating in this process (None: leave torch as it is);
               workers always use 1.
    n_action_steps, ensemble, ensemble_decay, inpaint: how chunks are executed (moss_plugins.sim.execution).
    noise:     MossPolicy's sampling-noise mode ("call" draws new noise at every re-plan, "episode"
               reuses one x_0 per episode), None keeps the policy's.
    num_steps: flow integration (Euler) steps per policy call, None keeps the policy's (its
               expert's ``num_inference_steps``: gr00t_n15 4, pi0 10); recorded in the settings.
    on_episode(i, record) is called as each episode finishes (progress bars).
    A worker that dies raises EvalWorkerError at once, naming the seeds it left unfinished."""
    from moss_plugins.sim.env import make_task

    make_task(task)  # unknown task -> KeyError listing the known ones
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {episodes}")
    if n_action_steps <= 0:
        raise ValueError(f"n_action_steps must be a positive int, got {n_action_steps}")
    if workers <= 0:
        raise ValueError(f"workers must be a positive int, got {workers}")
    from moss_plugins.sim.execution import ChunkExecutor

    ChunkExecutor(n_action_steps, ensemble, ensemble_decay, inpaint)  # bad settings fail before any episode runs
    if noise is not None and noise not in ("call", "episode"):
        raise ValueError(f"noise must be 'call' or 'episode' (or None: the policy's own), got {noise!r}")
    if num_steps is not None and (isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1):
        raise ValueError(f"num_steps must be a positive int (or None: the policy's own), got {num_steps!r}")
    execution = {"ensemble": ensemble, "ensemble_decay": ensemble_decay, "inpaint": inpaint}
    dead, zero = tuple(dead), tuple(zero)
    policy = _load(policy, noise, num_steps)  # in the parent: a broken checkpoint fails here, once, with its own message
    from moss_plugins.sim.recording import policy_env_kwargs

    env_kwargs = policy_env_kwargs(policy, modalities)
    check_env_sensors(task, env_kwargs)
    jobs = [(seed + i, n_action_steps, dead, zero) for i in range(episodes)]
    records: dict[int, dict[str, Any]] = {}

    def done(i: int, rec: dict[str, Any]) -> None:
        records[i] = rec
        if on_episode:
            on_episode(i, rec)

    import torch

    threads = torch.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    try:
        if workers <= 1 or episodes - (rerun is not None) <= 0:
            _evaluate_here(policy, task, jobs, env_kwargs, rerun, done, execution)
        else:
            _evaluate_pool(policy, task, jobs, env_kwargs, rerun, workers, done, execution)
    finally:
        torch.set_num_threads(threads)
    ordered = [records[i] for i in range(episodes)]
    return summarize(task, ordered, seed=seed, n_action_steps=n_action_steps, dead=list(dead), zero=list(zero),
                     modalities=list(env_kwargs["modalities"]), ensemble=ensemble, ensemble_decay=ensemble_decay, inpaint=inpaint,
                     noise=getattr(policy, "noise", None), num_steps=integration_steps(policy))


def _record_first(policy, task, job, env_kwargs, rerun, execution) -> dict[str, Any]:
    from moss_plugins.sim.recording import make_recording_env, run_recorded_episode

    env = make_recording_env(task, True, **env_kwargs)
    try:
        seed, n_action_steps, dead, zero = job
        return run_recorded_episode(env, policy, seed, rerun, n_action_steps, dead, zero, **execution)
    finally:
        env.close()


def _evaluate_here(policy, task, jobs, env_kwargs, rerun, done, execution) -> None:
    from moss_plugins.sim.env import MossSimEnv

    first = 0
    if rerun is not None:
        done(0, _record_first(policy, task, jobs[0], env_kwargs, rerun, execution))
        first = 1
    if first >= len(jobs):
        return
    env = MossSimEnv(task, **env_kwargs)
    try:
        for i in range(first, len(jobs)):
            done(i, run_episode(env, policy, *jobs[i], **execution))
    finally:
        env.close()


def _evaluate_pool(policy, task, jobs, env_kwargs, rerun, workers, done, execution) -> None:
    """Episodes on forked worker processes; the recorded first episode (if any) runs here meanwhile."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    first = 1 if rerun is not None else 0
    ctx = mp.get_context("fork")
    # a forked worker inherits the parent's loaded (and validated) policy: no second load, no pickling
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                               initargs=(policy, task, env_kwargs, execution))
    try:
        futures = {pool.submit(_worker_run, jobs[i]): i for i in range(first, len(jobs))}
        if rerun is not None:
            done(0, _record_first(policy, task, jobs[0], env_kwargs, rerun, execution))
        for future, i in futures.items():  # in seed order
            try:
                rec = future.result()
            except BrokenProcessPool:
                left = sorted(jobs[j][0] for f, j in futures.items() if not f.done() or f.exception() is not None)
                raise EvalWorkerError(
                    f"an evaluation worker stopped (killed, crashed or failed to start); unfinished seeds "
                    f"{left[0]}..{left[-1]} ({len(left)} episodes); nothing was retried") from None
            done(i, rec)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
