"""`moss experiment CONFIG --out DIR [--quick]`: the paper's tables in simulation, resumable."""

from __future__ import annotations

from pathlib import Path

import typer

from moss_core.cli.errors import handled


def register(app: typer.Typer) -> None:
    """experiment: the paper's tables re-run in simulation"""
    app.command("experiment")(experiment)


def experiment(
    config: Path = typer.Argument(Path("recipes/sim_table1.toml"), help="experiment TOML (or a shipped name)"),
    out: Path = typer.Option(Path("runs/sim_table1"), "--out", "-o", help="everything goes here; re-run to resume"),
    quick: bool = typer.Option(False, "--quick", help="the [quick] settings: a < 30 min smoke of every phase"),
    workers: int = typer.Option(0, "--workers", help="parallel jobs (0: the config's)"),
) -> None:
    """Collect -> pretrain the base policy -> fine-tune every variant -> evaluate -> tables and plots."""
    from moss_plugins.sim.experiment.runner import ExperimentError, load_experiment, run_experiment

    with handled(ExperimentError):
        exp = load_experiment(config, out, quick=quick)
        if workers:
            exp.config["workers"] = workers
        report = run_experiment(exp)
    typer.echo(f"report: {report}")
