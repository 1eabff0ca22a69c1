"""The build table: streams, their tokens, parameters, what trains in each stage, FLOPs."""

from __future__ import annotations

import dataclasses

from dataclasses import dataclass
from typing import Any
from unittest import mock

import torch
from rich.table import Table
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from moss_core import mixture
from moss_core.attention import joint_attention
from moss_core.model import MossModel


def count(params) -> int:
    return sum(p.numel() for p in params)


def inference_flops(model: MossModel, batch: dict[str, Any]) -> int:
    """FLOPs of one action chunk: observe once + all denoising steps (batch of 1)."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.sample(batch)
    return counter.get_total_flops()


@dataclass
class FlopCount:
    """FLOPs of one action chunk (batch 1), split so that bare + sum(streams) == total.

    streams[m]: the FLOPs of stream m's own modules (encoder, member blocks, head) plus its
                share of the joint attention: the query-key pairs where m's tokens are the
                queries, and those where the expert's tokens query m's keys
                (FLOPs of a pair block = 4 B N H T_q S_k, linear in both lengths, so the
                split is exact);
    bare:       everything else: backbone, expert, expert-expert attention = the bare
                expert's cost, which the streams do not change;
    tokens:     per member (``MossModel.member_names``), tokens in the joint attention.
    """

    total: int
    bare: int
    streams: dict[str, int]
    tokens: dict[str, int]


class _Root(nn.Module):
    """Gives every submodule its path in the model to the FLOP counter's module tracker
    (``sample`` is not a forward, so the tracker would otherwise name modules by type)."""

    def __init__(self, model: MossModel):
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, Any]) -> Any:
        return self.model.sample(batch)


def count_flops(model: MossModel, context_tokens: int = 256) -> FlopCount:
    """One method for every row: the model's twin on the meta device (no memory, no compute;
    the counts depend on shapes only), one counted ``sample``, the streams' modules read from
    the counter's per-module totals and the joint attention split by token pairs."""
    from moss_core.builder import build_from_config, example_batch

    twin = _meta_twin(model, build_from_config)
    batch = example_batch(twin, 1, context_tokens)
    calls: list[tuple[list[tuple[int, int]], int, int, int]] = []  # per call: [(T_q, S_k)], B, N, H

    def recording(members, mask=None, capture=False, **kwargs):
        ref = next(m for m in members if m.q is not None)
        B, _, N, H = ref.q.shape
        calls.append(([(0 if m.q is None else m.q.shape[1], m.k.shape[1]) for m in members], B, N, H))
        return joint_attention(members, mask, capture, **kwargs)

    root = _Root(twin)
    counter = FlopCounterMode(display=False)
    with mock.patch.object(mixture, "joint_attention", recording), counter:
        root(batch)
    total = counter.get_total_flops()
    per_module = {name: sum(c.values()) for name, c in counter.get_flop_counts().items()}
    n_expert = len(twin.expert.members())
    streams = {}
    for j, m in enumerate(twin.streams):
        own = _subtree_flops(per_module, f"_Root.model.streams.{m}")
        k = n_expert + j
        pairs = 0
        for lengths, B, N, H in calls:
            S = sum(s for _, s in lengths)
            expert_queries = sum(t for t, _ in lengths[:n_expert])
            pairs += 4 * B * N * H * (lengths[k][0] * S + expert_queries * lengths[k][1])
        streams[m] = own + pairs
    tokens = dict(zip(twin.member_names, (s for _, s in calls[0][0]))) if calls else {}
    return FlopCount(total, total - sum(streams.values()), streams, tokens)


def _meta_twin(model: MossModel, build_from_config) -> MossModel:
    """The model on the meta device, on the per-stream path: the counter credits FLOPs to the
    modules that run them, and the fused path runs a stream group outside its modules (the
    FLOPs are the same on both paths)."""
    if next(model.parameters()).is_meta and not model.config.fused_streams:
        return model
    with torch.device("meta"):
        return build_from_config(dataclasses.replace(model.config, fused_streams=False))


def _subtree_flops(per_module: dict[str, int], prefix: str) -> int:
    """FLOPs under ``prefix`` counted once: the tracker credits an op to every active module,
    so only the outermost tracked modules below the prefix are summed."""
    names = [n for n in per_module if n == prefix or n.startswith(prefix + ".")]
    outer = [n for n in names if not any(o != n and n.startswith(o + ".") for o in names)]
    return sum(per_module[n] for n in outer)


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
    from moss_core.builder import example_batch

    cfg = model.config
    batch = example_batch(model, 1, context_tokens)
    flops = count_flops(model, context_tokens)
    tokens, total_flops, stream_flops = flops.tokens, flops.total, flops.streams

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
    t.add_row("bare expert (backbone, expert, their attention)", "", "", "", "", "", _fmt(flops.bare))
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
