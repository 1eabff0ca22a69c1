"""`moss features --backbone NAME --data D [--set KEY=VALUE ...]`: a frozen backbone's h_t, stored
in the dataset as ``observation.vlm_features`` / ``observation.vlm_mask`` for the ``cached`` backbone."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from moss_core.cli.errors import handled


def register(app: typer.Typer) -> None:
    app.command("features")(features)


def parse_options(pairs: list[str]) -> dict:
    """['tokenizer=tok.model', 'vision={"num_heads": 2}'] -> {..}; a value is JSON where it parses, else text."""
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"backbone option '{pair}' is not KEY=VALUE")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def features(
    backbone: str = typer.Option(..., "--backbone", "-b", help="registered backbone (e.g. paligemma)"),
    data: Path = typer.Option(..., "--data", "-d", help="LeRobot v3 dataset directory (features are added to it)"),
    options: list[str] | None = typer.Option(None, "--set", help="backbone option KEY=VALUE (JSON values), repeatable"),
    dim: int | None = typer.Option(None, "--dim", help="h_t width; default: what the backbone's weights fix"),
    embodiment: str | None = typer.Option(None, "--embodiment", "-e", help="default: the dataset's robot_type"),
    batch_size: int = typer.Option(8, "--batch-size", help="frames per backbone call"),
    replace: bool = typer.Option(False, "--replace", help="overwrite features another backbone computed"),
    device: str = typer.Option("cpu", "--device"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Run a frozen backbone over a dataset once and store h_t per frame (fp16) for the cached backbone."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    from moss_core.data.lerobot import DatasetError
    from moss_core.features import compute_features
    from moss_core.io import CheckpointError
    from moss_core.vlm.requirements import MissingExtraError

    with handled(DatasetError, CheckpointError, MissingExtraError):
        opts = parse_options(list(options or []))
        bar = Progress(TextColumn(f"[bold]features ({backbone})"), BarColumn(bar_width=24), MofNCompleteColumn(),
                       TimeRemainingColumn(), disable=quiet)
        with bar:
            task = bar.add_task("frames", total=None)
            summary = compute_features(
                data, backbone, opts, dim=dim, embodiment=embodiment, batch_size=batch_size, replace=replace,
                device=device, progress=lambda done, total: bar.update(task, completed=done, total=total))
    typer.echo(f"{data}: observation.vlm_features [{summary['tokens']}, {summary['width']}] fp16 from "
               f"'{backbone}' (config {summary['config_hash'][:12]}); {summary['files']} data file(s) written, "
               f"{summary['skipped']} already done")
