"""Two processes on CPU (gloo), launched the way torchrun would (RANK/WORLD_SIZE env): each trains
its shard of the batch; DDP ranks end with identical weights, only rank 0 writes; FSDP (sharded
parameters and optimiser state) ends where DDP ends."""

from __future__ import annotations

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from moss_core.data.synthetic import write_synthetic

OV = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "checkpoint_every=100",
      "stage1.steps=2", "stage2.steps=2", "device=\"cpu\""]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, data: str, out: str, dump: str, strategy: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from moss_core.recipe import train
    from moss_core.recipe.distributed import DistContext, full_state_dict

    def save(model):
        sd = full_state_dict(model, DistContext(rank, world, rank, torch.device("cpu"), strategy))
        if sd:  # fsdp gathers the full state dict on rank 0 only
            torch.save({k: v.clone() for k, v in sd.items()}, f"{dump}/{strategy}-rank{rank}.pt")

    train("sim_pi0_small", data, out, OV + [f"distributed.strategy=\"{strategy}\""], on_end=save)


def _run(tmp_path, data, strategy):
    out, dump = tmp_path / strategy, tmp_path / "dump"
    dump.mkdir(exist_ok=True)
    mp.spawn(_worker, args=(2, _free_port(), str(data), str(out), str(dump), strategy), nprocs=2, join=True)
    return out, dump


@pytest.mark.slow  # two spawned processes, twice
def test_ddp_ranks_identical_and_fsdp_matches_ddp(tmp_path):
    from safetensors.torch import load_file

    data = write_synthetic(tmp_path / "syn", modalities=("torque", "tactile"), episodes=2, length=12)
    out, dump = _run(tmp_path, data, "ddp")
    w0, w1 = torch.load(dump / "ddp-rank0.pt"), torch.load(dump / "ddp-rank1.pt")
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)
    final = load_file(str(out / "final" / "model.safetensors"))
    assert all(torch.equal(final[k], w0[k]) for k in final)
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2, 3, 4]  # one writer (rank 0)
    assert all(torch.isfinite(torch.tensor(m["loss"])) for m in lines)

    out_f, _ = _run(tmp_path, data, "fsdp")
    sharded = load_file(str(out_f / "final" / "model.safetensors"))
    assert sharded.keys() == final.keys()
    for k in final:  # same math, other reduction order
        torch.testing.assert_close(sharded[k], final[k], rtol=1e-4, atol=1e-5, msg=k)
