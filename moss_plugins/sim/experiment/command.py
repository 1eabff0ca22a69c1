"""`moss experiment CONFIG --out DIR [--quick]`: the paper's tables in simulation, resumable;
`moss results RESULTS_JSON --out DIR`: the report of a results file on its own."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from moss_core.cli.errors import handled
from moss_core.extras import require, require_extra


def register(app: typer.Typer) -> None:
    """experiment, results: the paper's tables re-run in simulation"""
    app.command("experiment")(experiment)
    app.command("results")(results)


def experiment(
    config: Path = typer.Argument(Path("recipes/sim_table1.toml"), help="experiment TOML (or a shipped name)"),
    out: Path = typer.Option(Path("runs/sim_table1"), "--out", "-o", help="everything goes here; re-run to resume"),
    quick: bool = typer.Option(False, "--quick", help="the [quick] settings: a < 30 min smoke of every phase"),
    workers: int = typer.Option(0, "--workers", help="parallel jobs (0: the config's)"),
    until: str = typer.Option("", "--until", help="stop after this phase: collect, budget, pretrain, finetune or "
                                                  "evaluate; a re-run without it goes on from there"),
) -> None:
    """Collect -> pretrain the base policy -> fine-tune every variant -> evaluate -> tables and plots."""
    from moss_plugins.sim.experiment.runner import ExperimentError, load_experiment, run_experiment

    with handled(ExperimentError):
        require_extra("sim", "moss experiment")
        require_extra("viz", "moss experiment")
        exp = load_experiment(config, out, quick=quick, until=until)
        if workers:
            exp.config["workers"] = workers
        report = run_experiment(exp)
    typer.echo(f"stopped after {until}: {report}" if until else f"report: {report}")


def results(
    results_json: Path = typer.Argument(..., help="results JSON (moss.results/1)"),
    reference: Optional[str] = typer.Option(None, "--reference", help="variant every other row is tested against"),
    out: Path = typer.Option(Path("report"), "--out", "-o", help="output folder"),
    title: str = typer.Option("Results", "--title"),
    alpha: float = typer.Option(0.05, "--alpha", help="family-wise significance level (Holm)"),
) -> None:
    """Markdown tables, a JSON summary and a success plot from a results JSON."""
    from moss_plugins.sim.experiment.report import write_report
    from moss_plugins.sim.experiment.results import load_results

    with handled():
        require_extra("viz", "moss results")
        require("scipy", "moss results")  # the statistics (Fisher exact, Wilson intervals)
        rows, _ = load_results(results_json)
        paths = write_report(rows, out, reference, title, alpha)
    typer.echo(paths["markdown"].read_text())
    for kind, path in paths.items():
        typer.echo(f"{kind}: {path}")
