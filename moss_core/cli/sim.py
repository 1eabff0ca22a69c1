"""`moss collect` and `moss eval`: scripted demonstrations and closed-loop evaluation in robosuite."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=2)


def _check_task(task: str) -> None:
    from moss_plugins.sim.tasks import TASKS

    if task not in TASKS:
        from moss_plugins.sim.env import unknown_task_message

        _fail(unknown_task_message(task))


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("{task.fields[last]}"))


def register(app: typer.Typer) -> None:
    @app.command("collect")
    def collect_cmd(
        task: str = typer.Option(..., "--task", help="SortByWeight | FragileGrasp | BoardWipe"),
        episodes: int = typer.Option(..., "--episodes", help="episodes to write"),
        out: Path = typer.Option(..., "--out", help="dataset folder (LeRobot v3)"),
        seed: int = typer.Option(0, "--seed", help="first episode seed"),
        append: bool = typer.Option(False, "--append", help="add to an existing dataset with the same schema"),
        render: bool = typer.Option(False, "--render", help="also store observation.images.agentview"),
        modality: List[str] = typer.Option([], "--modality", help="extra registered modality to record"),
        keep_failures: bool = typer.Option(False, "--keep-failures", help="also write failed expert episodes"),
    ) -> None:
        """Record scripted-expert demonstrations as a LeRobot v3 dataset."""
        _check_task(task)
        if episodes <= 0:
            _fail(f"--episodes must be a positive int, got {episodes}")
        from moss_core.data.lerobot import DatasetError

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

            try:
                res = collect(task, episodes, out, seed=seed, append=append, render=render, modalities=modality,
                              keep_failures=keep_failures, on_episode=tick)
            except (DatasetError, KeyError, ValueError) as exc:
                _fail(str(exc).strip("'\"").replace("pass append=True", "pass --append"))
        typer.echo(f"wrote {res['written']} episodes to {res['path']} (expert success {res['successes']}/"
                   f"{res['attempts']}, failures {res['failures'] or '{}'}, next seed {res['next_seed']})")
        if res["written"] < episodes:
            _fail(f"only {res['written']} of {episodes} episodes succeeded within {res['attempts']} attempts")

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
        rerun: Optional[Path] = typer.Option(None, "--rerun", help="also record the first episode (seed --seed) "
                                             "to this .rrd: signals, predicted futures, attention, events"),
        fused_streams: Optional[bool] = typer.Option(None, "--fused-streams/--per-stream", help="run the streams "
                                                     "fused or one by one (default: as the checkpoint was trained)"),
    ) -> None:
        """Closed-loop success rate of a trained policy (95% Wilson interval, failure reasons)."""
        _check_task(task)
        if episodes <= 0:
            _fail(f"--episodes must be a positive int, got {episodes}")
        if not checkpoint.exists():
            _fail(f"checkpoint {checkpoint} does not exist")
        from moss_plugins.sim.evaluate import evaluate

        with _progress() as bar:
            job = bar.add_task(f"eval {task}", total=episodes, last="")
            ok = [0]

            def tick(i, rec):
                ok[0] += rec["success"]
                bar.advance(job)
                bar.update(job, last=f"{ok[0]}/{i + 1} ok" + ("" if rec["success"] else f", last: {rec['failure']}"))

            try:
                if workers > 1 and fused_streams is None:
                    policy = str(checkpoint)
                else:  # the forked workers inherit a loaded policy
                    from moss_core.policy import MossPolicy

                    policy = MossPolicy.from_checkpoint(checkpoint, fused_streams=fused_streams)
                res = evaluate(policy, task, episodes, seed=seed, n_action_steps=n_action_steps, dead=dead, zero=zero,
                               workers=workers, on_episode=tick)
            except (KeyError, ValueError, FileNotFoundError) as exc:
                _fail(str(exc).strip("'\""))
        lo, hi = res["ci95"]
        typer.echo(f"{task}: success {res['successes']}/{res['episodes']} = {res['success_rate']:.1%} "
                   f"(95% Wilson CI {lo:.1%}-{hi:.1%})")
        for reason, count in sorted(res["failures"].items(), key=lambda kv: -kv[1]):
            typer.echo(f"  {reason or 'unknown'}: {count}")
        res["checkpoint"] = str(checkpoint)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(f".{out.name}.tmp")
            tmp.write_text(json.dumps(res, indent=2))
            tmp.replace(out)
            typer.echo(f"results written to {out}")
        if rerun is not None:
            from moss_core.policy import MossPolicy
            from moss_plugins.sim.recording import record_episode

            rec = record_episode(MossPolicy.from_checkpoint(checkpoint, fused_streams=fused_streams), task, seed, rerun, n_action_steps, dead, zero)
            typer.echo(f"recording of seed {seed} ({'success' if rec['success'] else rec['failure']}) written to "
                       f"{rerun}; open it with: rerun {rerun}")
