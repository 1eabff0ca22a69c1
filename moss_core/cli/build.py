"""`moss build` (a MoSS model from names, with its table) and `moss list` (the registry)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.table import Table

from moss_core.cli.errors import handled

# Wide enough for the build table when piped (rich falls back to 80 columns otherwise).
console = Console(width=None if sys.stdout.isatty() else 150)


def register(app: typer.Typer) -> None:
    app.command("build")(build)
    app.command("list")(list_cmd)


def build(
    embodiment: str = typer.Option("franka", "--embodiment", "-e", help="registered name or path to a TOML file"),
    modalities: str = typer.Option("tactile,torque", "--modalities", "-m", help="comma-separated; '' for none"),
    expert: str = typer.Option("gr00t_n15", "--expert", help="registered action expert"),
    size: str = typer.Option("small", "--size", help="expert size: small | full"),
    backbone: str = typer.Option("lowdim", "--backbone", help="registered backbone producing h_t"),
    variant: str = typer.Option("moss", "--variant", help="moss | single_stream | base"),
    no_future_prediction: bool = typer.Option(False, "--no-future-prediction"),
    weights: Optional[Path] = typer.Option(None, "--weights", help="pretrained expert checkpoint: file, shard index or folder"),
    expert_override: Optional[List[str]] = typer.Option(
        None, "--expert-override", help="expert config field KEY=VALUE (TOML value), e.g. mask_vl_padding=false; repeatable"),
    out: Optional[Path] = typer.Option(None, "--out", help="write config.json + model.safetensors here"),
    force: bool = typer.Option(False, "--force", help="replace a model or trained run already in --out"),
    context_tokens: int = typer.Option(256, "--context-tokens", help="h_t length assumed for FLOPs (cached backbone)"),
) -> None:
    """Build a MoSS model around an action expert and print its streams, parameters and FLOPs."""
    import torch

    from moss_core.builder import build_from_config, build_policy, make_config
    from moss_core.model_files import save_model
    from moss_core.build_table import model_table
    from moss_core.recipe.schema import parse_override

    with handled():
        if out is not None:
            check_out_folder(out, force)  # before any building: refuse or fail fast
        overrides = dict(parse_override(o) for o in expert_override or []) or None
        config = make_config(embodiment, modalities, expert, size, backbone, variant, not no_future_prediction,
                             expert_overrides=None if weights is not None else overrides)
        with console.status(f"building {config.expert} ({config.size}) with {len(config.modalities)} stream(s)..."):
            if weights is not None:
                model = build_policy(embodiment, modalities, expert, size, backbone, variant,
                                     not no_future_prediction, expert_overrides=overrides, weights=weights)
            elif out is not None:
                model = build_from_config(config)
            else:  # nothing needs real memory: count on the meta device
                with torch.device("meta"):
                    model = build_from_config(config)
        console.print(model_table(model, context_tokens=context_tokens, weights_report=model.weights_report
                                  if weights is not None else None))
        if out is not None:
            with console.status(f"writing {out}..."):
                save_model(model, out)
            console.print(f"wrote {out / 'config.json'} and {out / 'model.safetensors'}")


def check_out_folder(out: Path, force: bool) -> None:
    """``--out`` must not hold a model or a run (unless ``force``) and must be writable, checked up front."""
    import os

    from moss_core.io import atomic_write_bytes

    held = [p for p in ("config.json", "model.safetensors", "final", "run.json", "checkpoints") if (out / p).exists()]
    if held and not force:
        raise ValueError(f"--out {out} already holds {', '.join(held)} (a model or a trained run); choose another "
                         "folder or pass --force to replace it")
    out.mkdir(parents=True, exist_ok=True)
    probe = out / f".moss-write-probe-{os.getpid()}"
    atomic_write_bytes(probe, b"")  # PermissionError / read-only / full disk: one line, before building
    probe.unlink()


def list_cmd(
    group: Optional[str] = typer.Argument(None, help="modalities | embodiments | experts | backbones | commands "
                                          "(default: all)"),
) -> None:
    """Show every registered modality, embodiment, expert, backbone and command plugin, and its package."""
    from moss_core.registry import GROUPS, REGISTRY, SINGULAR, UnknownGroupError

    with handled():
        if group is not None and group not in GROUPS:
            raise UnknownGroupError(group)
        failures = []
        for g in [group] if group else GROUPS:
            table = Table(title=g, title_justify="left")
            for col in ("name", "details", "package"):
                table.add_column(col)
            for e in REGISTRY.entries(g):
                table.add_row(e.name, _details(g, e.obj), e.package)
            console.print(table)
            failures += REGISTRY.failures(g)
        if failures:
            for f in failures:
                console.print(f"[red]error:[/] {SINGULAR[f.group]} '{f.name}' from package {f.package} failed to load: {f.error}")
            raise typer.Exit(1)


def _details(group: str, obj) -> str:
    if group == "modalities":
        return f"dim {obj.dim}" + (f", {obj.units}" if obj.units else "") + (f" - {obj.description}" if obj.description else "")
    if group == "embodiments":
        sensors = ", ".join(f"{k} {v.dim}" for k, v in obj.sensors.items()) or "none"
        return f"action {obj.action.dim} ({obj.action.kind}), state {obj.state.dim}, sensors: {sensors}"
    if group == "experts":
        sizes = ", ".join(obj.configs)
        flow = getattr(getattr(obj, "flow", None), "name", "?")
        return f"sizes: {sizes}; flow: {flow}"
    if group == "backbones":
        return "reads: " + (", ".join(obj.input_keys) or "-")
    if group == "commands":
        doc = (getattr(obj, "__doc__", None) or "").strip()
        return doc.splitlines()[0] if doc else ""
    return ""

