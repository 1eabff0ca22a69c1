"""`moss train RECIPE --data DIR --out RUN_DIR [key=value ...]` and `moss train --resume RUN_DIR`.

The same command runs under ``torchrun --nproc_per_node N -m moss_core.cli train ...``
(DistributedDataParallel, or FSDP with ``distributed.strategy=fsdp``); rank 0 prints and writes.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import List, Optional

import typer

from moss_core.cli.errors import handled


def register(app: typer.Typer) -> None:
    app.command("train")(train)


def train(
    recipe: Optional[str] = typer.Argument(None, help="shipped recipe name (sim_gr00t_small, ...) or a TOML path"),
    overrides: Optional[List[str]] = typer.Argument(None, help="recipe overrides KEY=VALUE, e.g. stage2.steps=500 lambda_phy=0.2"),
    data: Optional[Path] = typer.Option(None, "--data", "-d", help="LeRobot v3 dataset directory"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="run directory (checkpoints, metrics.jsonl, final/)"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="continue this run directory from its latest checkpoint"),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="stop after this global step (resume later)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Train a MoSS policy with a two-stage recipe (stage 1: streams on L_phy; stage 2: all on L)."""
    from moss_core.data.lerobot import DatasetError
    from moss_core.recipe.checkpoint import CheckpointError
    from moss_core.recipe.runner import train as run
    from moss_core.recipe.schema import RecipeError

    overrides = list(overrides or [])
    if recipe is not None and "=" in recipe:  # `moss train --resume RUN stage2.steps=900`
        overrides.insert(0, recipe)
        recipe = None
    main = int(os.environ.get("RANK", "0")) == 0
    run_dir = resume if resume is not None else out
    try:
        with handled(RecipeError, DatasetError, CheckpointError):
            if resume is not None:
                run_dir = run(recipe, data, resume, overrides, resume=True, max_steps=max_steps,
                              progress=main and not quiet)
            else:
                if recipe is None or data is None or out is None:
                    raise RecipeError("usage: moss train RECIPE --data DIR --out RUN_DIR [KEY=VALUE ...] | "
                                      "moss train --resume RUN_DIR")
                run_dir = run(recipe, data, out, overrides, max_steps=max_steps, progress=main and not quiet)
    except KeyboardInterrupt:
        if main:
            from moss_core.recipe.checkpoint import latest_checkpoint

            latest = latest_checkpoint(run_dir) if run_dir is not None else None
            saved = f"the last checkpoint is {latest}; " if latest else "no checkpoint was written yet; "
            typer.echo(f"interrupted: {saved}resume with: moss train --resume {run_dir}", err=True)
        raise typer.Exit(130) from None
    if main:
        final = run_dir / "final"
        where = final if final.exists() else run_dir
        typer.echo(f"run: {run_dir}  policy checkpoint: {where}  metrics: {run_dir / 'metrics.jsonl'}")
