"""The build table: streams, their tokens, parameters, what trains in each stage, FLOPs."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from rich.table import Table
from torch.utils.flop_counter import FlopCounterMode

from moss_core.model import MossModel


def count(params) -> int:
    return sum(p.numel() for p in params)


def inference_flops(model: MossModel, batch: dict[str, Any]) -> int:
    """FLOPs of one action chunk: observe once + all denoising steps (batch of 1)."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.sample(batch)
    return counter.get_total_flops()


def member_tokens(model: MossModel, batch: dict[str, Any]) -> dict[str, int]:
    """Tokens each member contributes to the joint attention, per denoising pass."""
    with torch.no_grad():
        ctx = model.expert.observe(model.observation(batch))
        H, A = model.config.horizon, model.expert.config.action_dim
        dev = batch["observation.state"].device
        x = torch.zeros(1, H, A, device=dev)
        tau = torch.zeros(1, device=dev)
        futs = {m: torch.zeros(1, H, s.dim, device=dev) for m, s in model.streams.items()}
        _, _, res = model.velocity(batch, ctx, x, tau, futs, {m: tau for m in model.streams})
    return {name: h.shape[1] for name, h in zip(model.member_names, res.hidden)}


def model_table(model: MossModel, context_tokens: int = 256, weights_report=None) -> Table:
    from moss_core.builder import build_from_config, example_batch

    cfg = model.config
    batch = example_batch(model, 1, context_tokens)
    tokens = member_tokens(model, batch)
    total_flops = inference_flops(model, batch)
    stream_flops = {}
    for m in model.streams:  # a stream's share = FLOPs with it minus FLOPs without it
        keep = [(n, d) for n, d in zip(cfg.modalities, cfg.modality_dims) if n != m]
        sub_cfg = dataclasses.replace(cfg, modalities=tuple(n for n, _ in keep), modality_dims=tuple(d for _, d in keep),
                                      variant=cfg.variant if keep else "base")
        with torch.device("meta"):
            sub = build_from_config(sub_cfg)
            stream_flops[m] = total_flops - inference_flops(sub, example_batch(sub, 1, context_tokens))

    title = (f"MoSS: {cfg.expert} ({cfg.size}) on {cfg.embodiment}, variant {cfg.variant}, "
             f"H={cfg.horizon}, {model.expert.config.num_inference_steps} denoising steps")
    if model.streams and cfg.stream_width:
        title += f", streams at width {cfg.stream_width} (expert {model.expert.width})"
    if model.streams and cfg.silent_start:
        title += ", silent start (read gates closed)"
    t = Table(title=title, title_justify="left")
    for col in ("part", "tokens", "params", "stage 1", "stage 2", "source", "FLOPs/chunk"):
        t.add_column(col, justify="right" if col in ("tokens", "params", "FLOPs/chunk") else "left")
    src_expert = "checkpoint" if weights_report is not None else "random init"
    bb = count(model.backbone_parameters())
    t.add_row(f"backbone ({cfg.backbone})", str(batch_tokens(model, batch)), f"{bb:,}", "frozen", "per recipe", "random init", "")
    for name, member in zip(model.member_names, model.expert.members()):
        t.add_row(f"expert: {name}", str(tokens[name]), f"{count(member.parameters()):,}", "frozen", "trained", src_expert, "")
    shared = count(model.expert.parameters()) - sum(count(m.parameters()) for m in model.expert.members())
    if shared:
        t.add_row("expert: shared (encoders, VL layers)", "", f"{shared:,}", "frozen", "trained", src_expert, "")
    for m, s in model.streams.items():
        t.add_row(f"stream: {m} (d={s.dim})", str(tokens[m]), f"{count(s.parameters()):,}", "trained", "trained",
                  "new", _fmt(stream_flops[m]))
    if model.single is not None:
        t.add_row("single-stream tokens", "", f"{count(model.single.parameters()):,}", "trained", "trained", "new", "")
    total = count(model.parameters())
    stage1 = count(model.stream_parameters())
    t.add_row("[bold]total[/]", str(sum(tokens.values())), f"[bold]{total:,}[/]", f"{stage1:,} trainable",
              f"{total - bb:,} + backbone", "", f"[bold]{_fmt(total_flops)}[/]")
    if weights_report is not None and getattr(weights_report, "summary", None):
        t.caption = weights_report.summary()
    return t


def batch_tokens(model: MossModel, batch) -> int:
    with torch.no_grad():
        feats, _ = model.backbone(batch)
    return feats.shape[1]


def _fmt(n: float) -> str:
    for unit, div in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("K", 1e3)):
        if n >= div:
            return f"{n / div:.2f} {unit}"
    return f"{n:.0f}"
