"""Distributed training under ``torchrun``: one process per device, each its own batch shard.

Nothing here launches processes: ``torchrun --nproc_per_node N -m moss_core.cli train ...``
(or any launcher that sets RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT) does.
With WORLD_SIZE unset or 1 everything is a no-op and the plain model trains.

Strategies (recipe ``distributed.strategy``):
    ddp   DistributedDataParallel: replicated weights, gradients all-reduced (averaged).
          Rebuilt at each stage start, since DDP fixes the trainable set at construction.
    fsdp  FSDP2 ``fully_shard`` on the loss module: parameters, gradients and optimiser state
          sharded across ranks (for full-size experts); full state dicts gathered for
          checkpoints.  Per-parameter sharding keeps mixed frozen/trainable groups legal.
Backend "auto": nccl when the device is CUDA, gloo on CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistContext:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    strategy: str = "ddp"

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def pick_device(name: str, local_rank: int) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("recipe device 'cuda' but no CUDA device is visible; use device=\"cpu\" or \"auto\"")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if name != "cpu":
        raise ValueError(f"device '{name}' not in auto, cpu, cuda")
    return torch.device("cpu")


def setup(device: str = "auto", strategy: str = "ddp", backend: str = "auto") -> DistContext:
    """Read the launcher's environment; init the process group when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    dev = pick_device(device, local_rank)
    ctx = DistContext(rank, world, local_rank, dev, strategy)
    if world > 1 and not dist.is_initialized():
        if backend == "auto":
            backend = "nccl" if dev.type == "cuda" else "gloo"
        if backend not in ("nccl", "gloo"):
            raise ValueError(f"distributed.backend '{backend}' not in auto, nccl, gloo")
        dist.init_process_group(backend=backend, rank=rank, world_size=world,
                                **({"device_id": dev} if dev.type == "cuda" else {}))
    return ctx


def teardown(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def mean_over_ranks(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Average logged scalars over ranks (every rank must call it at the same step)."""
    if not ctx.enabled or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return {k: float(v) / ctx.world for k, v in zip(keys, t.tolist())}


class LossModule(nn.Module):
    """forward(batch, ...) = model.compute_loss(batch, ...), so DDP/FSDP hooks see the step."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, Any], lambda_phy: float, use_action_loss: bool,
                generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        return self.model.compute_loss(batch, lambda_phy=lambda_phy, use_action_loss=use_action_loss,
                                       generator=generator)


def wrap(model: nn.Module, ctx: DistContext) -> nn.Module:
    """The module the step calls.  DDP: a fresh wrapper per stage; fsdp: shard once (idempotent)."""
    loss = getattr(model, "_moss_loss_module", None)
    if loss is None:
        loss = LossModule(model)
        object.__setattr__(model, "_moss_loss_module", loss)
    if not ctx.enabled:
        return loss
    if ctx.strategy == "fsdp":
        from torch.distributed.fsdp import fully_shard

        if not getattr(loss, "_moss_sharded", False):
            fully_shard(loss)
            loss._moss_sharded = True
        return loss
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    # a dropped stream, or a future head without L_phy, leaves trainable tensors unused
    return DDP(loss, device_ids=ids, find_unused_parameters=True)


def full_state_dict(model: nn.Module, ctx: DistContext) -> dict[str, torch.Tensor]:
    """Unsharded model state dict (keys as ``model.state_dict()``), on CPU; every rank calls it."""
    if ctx.enabled and ctx.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        sd = get_model_state_dict(model._moss_loss_module,
                                  options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        return {k.removeprefix("model."): v for k, v in sd.items()}
    return {k: v.detach().cpu() for k, v in model.state_dict().items()}


def optimizer_state(model: nn.Module, opt: torch.optim.Optimizer, ctx: DistContext) -> dict[str, Any]:
    if ctx.enabled and ctx.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        return get_optimizer_state_dict(model._moss_loss_module, opt,
                                        options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return opt.state_dict()


def load_optimizer_state(model: nn.Module, opt: torch.optim.Optimizer, state: dict[str, Any], ctx: DistContext) -> None:
    if ctx.enabled and ctx.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        set_optimizer_state_dict(model._moss_loss_module, opt, state,
                                 options=StateDictOptions(full_state_dict=True))
        return
    opt.load_state_dict(state)
