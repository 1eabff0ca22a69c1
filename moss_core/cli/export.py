"""`moss export RUN --out DIR`: a trained policy's action expert in the released layout it came from."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from moss_core.cli.errors import handled


def register(app: typer.Typer) -> None:
    app.command("export")(export)


def export(
    run: Path = typer.Argument(..., help="run dir (its final/, else latest checkpoint) or a saved moss model"),
    out: Path = typer.Option(..., "--out", "-o", help="folder for the released-layout checkpoint"),
    max_shard_bytes: Optional[int] = typer.Option(None, "--max-shard-bytes", help="shard above this many bytes"),
) -> None:
    """Write the policy's expert as a GR00T N1.5 / pi0 checkpoint (loadable with --weights)."""
    from moss_core.export import export_expert

    with handled():
        folder = export_expert(run, out, max_shard_bytes)
    typer.echo(f"exported expert to {folder}")
