"""`moss collect` and `moss eval`: scripted demonstrations and closed-loop evaluation in robosuite."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from moss_core.cli.errors import fail, handled
from moss_core.extras import MissingExtraError, require_extra
from moss_core.io import atomic_write_json


def _quiet(verbose: bool) -> None:
    from moss_plugins.sim.verbosity import set_verbose

    set_verbose(verbose)


def _check_task(task: str) -> None:
    try:
        require_extra("sim", "the simulation suite")
    except MissingExtraError as exc:
        fail(str(exc))
    from moss_plugins.sim.tasks import TASKS

    if task not in TASKS:
        from moss_plugins.sim.env import unknown_task_message

        fail(unknown_task_message(task))


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.fields[last]}"))


def register(app: typer.Typer) -> None:
    """collect, eval: scripted demonstrations and closed-loop evaluation in robosuite"""
    @app.command("collect")
    def collect_cmd(
        task: str = typer.Option(..., "--task", help="SortByWeight | FragileGrasp | BoardWipe | SoftGrasp"),
        episodes: int = typer.Option(..., "--episodes", help="episodes to write"),
        out: Path = typer.Option(..., "--out", help="dataset folder (LeRobot v3)"),
        seed: int = typer.Option(0, "--seed", help="first episode seed"),
        append: bool = typer.Option(False, "--append", help="add to an existing dataset with the same schema"),
        render: bool = typer.Option(False, "--render", help="also store observation.images.agentview"),
        modality: List[str] = typer.Option([], "--modality", help="extra registered modality to record"),
        keep_failures: bool = typer.Option(False, "--keep-failures", help="also write failed expert episodes"),
        action_noise: Optional[float] = typer.Option(None, "--action-noise", help="std of the noise on the executed "
                                           "translation (action units); the stored action is the expert's correction; "
                                           "default: the task's (0.1 SortByWeight, FragileGrasp, SoftGrasp; 0 BoardWipe)"),
        quiet_at_object: Optional[bool] = typer.Option(None, "--quiet-at-object/--noisy-at-object",
                                                       help="grasp tasks: pause that noise while the expert descends to "
                                                       "the object and closes on it (default: the task's; SoftGrasp quiet)"),
        verbose: bool = typer.Option(False, "--verbose", help="show robosuite's own log lines (controller, macros)"),
    ) -> None:
        """Record scripted-expert demonstrations as a LeRobot v3 dataset."""
        _quiet(verbose)
        _check_task(task)
        if episodes <= 0:
            fail(f"--episodes must be a positive int, got {episodes}")
        if action_noise is not None and action_noise < 0:
            fail(f"--action-noise must be >= 0, got {action_noise}")
        if quiet_at_object is not None:  # before the progress bar, in the flag's own words
            from moss_plugins.sim.demonstrators import refuse_unless_grasp_task

            with handled():
                refuse_unless_grasp_task(task, "--quiet-at-object/--noisy-at-object exist")
        from moss_plugins.sim.collect import collect

        with _progress() as bar:
            job = bar.add_task(f"collect {task}", total=episodes, last="")
            ok = [0, 0]

            def tick(i, rec):
                ok[0] += rec["success"]
                ok[1] += 1
                mark = "ok" if rec["success"] else rec["failure"]
                if rec["success"] or keep_failures:
                    bar.advance(job)
                bar.update(job, last=f"seed {rec['seed']}: {mark}  (expert {ok[0]}/{ok[1]})")

            with handled():
                res = collect(task, episodes, out, seed=seed, append=append, render=render, modalities=modality,
                              keep_failures=keep_failures, on_episode=tick, action_noise=action_noise,
                              quiet_at_object=quiet_at_object)
        typer.echo(f"wrote {res['written']} episodes to {res['path']} (expert success {res['successes']}/"
                   f"{res['attempts']}, failures {res['failures'] or '{}'}, next seed {res['next_seed']})")
        if res["written"] < episodes:
            fail(f"only {res['written']} of {episodes} episodes succeeded within {res['attempts']} attempts")

    @app.command("eval")
    def eval_cmd(
        checkpoint: Path = typer.Argument(..., help="run or checkpoint folder for MossPolicy.from_checkpoint"),
        task: str = typer.Option(..., "--task"),
        episodes: int = typer.Option(50, "--episodes"),
        seed: int = typer.Option(1000, "--seed", help="first evaluation seed (collection uses 0..)"),
        out: Optional[Path] = typer.Option(None, "--out", help="results JSON"),
        n_action_steps: int = typer.Option(8, "--n-action-steps", help="actions executed per predicted chunk"),
        dead: List[str] = typer.Option([], "--dead", help="sensor treated as failed (stream masked, reading zeroed)"),
        zero: List[str] = typer.Option([], "--zero", help="sensor whose reading is zeroed (stream kept)"),
        workers: int = typer.Option(1, "--workers", help="parallel env processes"),
        ensemble: int = typer.Option(1, "--ensemble", help="temporal ensembling: average the last N chunks' "
                                     "actions for each step (1 = plain chunk execution)"),
        inpaint: int = typer.Option(0, "--inpaint", help="real-time chunking: keep the next K actions the last "
                                    "chunk committed to and inpaint the new chunk from them (0 = off)"),
        noise: Optional[str] = typer.Option(None, "--noise", help="sampling noise: 'call' (new at every re-plan) "
                                            "or 'episode' (one x_0 per episode); default: the policy's"),
        num_steps: Optional[int] = typer.Option(None, "--num-steps", help="flow integration steps per policy call "
                                                "(default: the expert's, gr00t_n15 4, pi0 10)"),
        rerun: Optional[Path] = typer.Option(None, "--rerun", help="record the first episode (seed --seed) while it "
                                             "is evaluated to this .rrd: signals, predicted futures, attention, events"),
        modality: List[str] = typer.Option([], "--modality", help="extra registered modality for the env to observe "
                                           "(the checkpoint's embodiment and streams are always there)"),
        verbose: bool = typer.Option(False, "--verbose", help="show robosuite's own log lines (controller, macros)"),
        fused_streams: Optional[bool] = typer.Option(None, "--fused-streams/--per-stream", help="run the streams "
                                                     "fused or one by one (default: as the checkpoint was trained)"),
    ) -> None:
        """Closed-loop success rate of a trained policy (95% Wilson interval, failure reasons)."""
        _quiet(verbose)
        _check_task(task)
        if episodes <= 0:
            fail(f"--episodes must be a positive int, got {episodes}")
        if num_steps is not None and num_steps <= 0:
            fail(f"--num-steps must be a positive int, got {num_steps}")
        if not checkpoint.exists():
            fail(f"checkpoint {checkpoint} does not exist")
        from moss_core.policy import MossPolicy
        from moss_plugins.sim.evaluate import EvalWorkerError, evaluate

        try:  # in this process, before any worker starts: a broken checkpoint is one line, at once
            with handled():
                policy = MossPolicy.from_checkpoint(checkpoint, fused_streams=fused_streams)
        except typer.Exit:
            raise
        except Exception as exc:  # a corrupt file the loader does not name (safetensors, torch)
            fail(f"cannot load checkpoint {checkpoint}: {type(exc).__name__}: {exc}")
        with _progress() as bar:
            job = bar.add_task(f"eval {task}", total=episodes, last="")
            ok = [0]

            def tick(i, rec):
                ok[0] += rec["success"]
                bar.advance(job)
                bar.update(job, last=f"{ok[0]}/{i + 1} ok" + ("" if rec["success"] else f", last: {rec['failure']}"))

            with handled(EvalWorkerError):
                res = evaluate(policy, task, episodes, seed=seed, n_action_steps=n_action_steps, dead=dead, zero=zero,
                               modalities=modality, workers=workers, on_episode=tick, rerun=rerun,
                               ensemble=ensemble, noise=noise, inpaint=inpaint, num_steps=num_steps)
        lo, hi = res["ci95"]
        typer.echo(f"{task}: success {res['successes']}/{res['episodes']} = {res['success_rate']:.1%} "
                   f"(95% Wilson CI {lo:.1%}-{hi:.1%})")
        kinds = res["failure_kinds"]
        typer.echo(f"  failures: {kinds['execution']} execution, {kinds['decision']} hidden decision")
        for reason, count in sorted(res["failures"].items(), key=lambda kv: -kv[1]):
            kind = "decision" if reason in res["decision_failures"] else "execution"
            typer.echo(f"  {reason or 'unknown'} ({kind}): {count}")
        reached = ", ".join(f"{p} {n}" for p, n in res["phases"].items())
        typer.echo(f"  phases reached: {reached}; execution failures stalled at: {res['stalled_at'] or '{}'}")
        res["checkpoint"] = str(checkpoint)
        if out is not None:
            atomic_write_json(out, res)
            typer.echo(f"results written to {out}")
        if rerun is not None:
            rec = res["per_episode"][0]
            typer.echo(f"recording of seed {seed} ({'success' if rec['success'] else rec['failure']}) written to "
                       f"{rerun}; open it with: rerun {rerun}")
