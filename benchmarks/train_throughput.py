"""Training throughput of the small sim recipes, and the memory one full-size step needs.

    python benchmarks/train_throughput.py [--quick] [--recipes sim_gr00t_small,sim_pi0_small]
                                          [--steps 30] [--threads 1] [--no-ddp] [--no-memory]
                                          [--out benchmarks/results/train_throughput.json]

1. Samples/s of stage 1 (expert frozen, L_phy) and stage 2 (all, L_act + lambda_phy L_phy)
   of each recipe on a synthetic robosuite_panda dataset (tactile + torque + 12-d
   environment state), through the real runner, in one process and in two DDP processes
   (``torchrun --nproc_per_node 2``, gloo, each rank one thread; the recipe's ``batch_size`` is
   the global batch, split over the ranks, so samples/s = batch_size x steps/s either way).  steps/s is read back from metrics.jsonl, the first
   logged interval (warm-up) dropped.
2. The memory of one training step at full size for both experts, batch 32, both stages:
   parameters, gradients (trainable parameters only), AdamW state (two fp32 moments per
   trainable parameter) and activations (every tensor autograd saves for backward during
   ``compute_loss``, parameters excluded; views are not deduplicated, so an upper bound),
   counted on the meta device (nothing is allocated), and measured with
   ``torch.cuda.max_memory_allocated`` where a GPU is present.
--quick: sim_gr00t_small, 6 steps per stage, one process, memory at small size (a check that
the script works, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from moss_core.io import atomic_write_json

GiB = 2**30


# -- throughput ---------------------------------------------------------------------------------
def overrides(steps: int, threads: int) -> list[str]:
    return [f"stage1.steps={steps}", f"stage2.steps={steps}", "log_every=3", f"checkpoint_every={10 * steps}",
            f"cpu_threads={threads}", "device=cpu"]


def rates(run: Path, batch: int) -> dict[str, float]:
    """Samples/s per stage: the global batch (the runner splits it over the ranks) x steps/s."""
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    out = {}
    for stage in ("stage1", "stage2"):
        r = [m["steps_per_s"] for m in lines if m.get("stage") == stage and "steps_per_s" in m][1:]
        out[stage] = batch * sum(r) / len(r) if r else float("nan")
    return out


def throughput(recipe: str, data: Path, work: Path, steps: int, threads: int, world: int) -> dict:
    from moss_core.recipe import load_recipe

    rec = load_recipe(recipe)
    run = work / f"{recipe}-{world}"
    # one process and DDP are measured the same way: a fresh `moss train` process per rank
    launcher = ([sys.executable] if world == 1 else
                [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={world}", "--master_port=29517"])
    cmd = [*launcher, "-m", "moss_core.cli", "train", recipe, *overrides(steps, threads), "--data", str(data),
           "--out", str(run), "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    subprocess.run(cmd, check=True, env=env)
    return {"recipe": recipe, "processes": world, "batch_per_process": rec.batch_size // world,
            **{f"{k}_samples_per_s": v for k, v in rates(run, rec.batch_size).items()}}


# -- memory of one step ---------------------------------------------------------------------------
def step_memory(expert: str, size: str, batch: int, stage: str, device: str) -> dict:
    """Bytes of parameters, gradients, AdamW state and saved activations for one step."""
    from moss_core.builder import build_policy, example_batch

    dev = torch.device(device)
    with torch.device(dev):
        model = build_policy("robosuite_panda", ["tactile", "torque"], expert=expert, size=size,
                             backbone_kwargs={"env_dim": 12}).train()
    trainable = list(model.stream_parameters()) if stage == "stage1" else list(model.parameters())
    ids = {id(p) for p in trainable}
    for p in model.parameters():
        p.requires_grad_(id(p) in ids)
    def size_of(ts):
        return sum(t.numel() * t.element_size() for t in ts)

    params, grads = size_of(model.parameters()), size_of(trainable)
    adam = sum(2 * p.numel() * 4 for p in trainable)
    param_ids = {id(p) for p in model.parameters()}
    saved = [0]

    def pack(t):
        if id(t) not in param_ids:
            saved[0] += t.numel() * t.element_size()
        return t

    data = example_batch(model, batch)
    measured = None
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = model.compute_loss(data, use_action_loss=stage != "stage1")["loss"]
    if dev.type == "cuda":
        opt = torch.optim.AdamW(trainable, lr=1e-5)
        loss.backward()
        opt.step()
        torch.cuda.synchronize()
        measured = torch.cuda.max_memory_allocated()
    return {"expert": expert, "size": size, "batch": batch, "stage": stage, "params": params, "grads": grads,
            "adamw": adam, "activations": saved[0], "total": params + grads + adam + saved[0],
            "measured_peak": measured}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--recipes", default="sim_gr00t_small,sim_pi0_small")
    ap.add_argument("--steps", type=int, default=30, help="steps measured per stage")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-ddp", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/train_throughput.json"))
    args = ap.parse_args()
    if args.quick:
        args.recipes, args.steps, args.no_ddp = "sim_gr00t_small", 6, True
    console = Console(width=None if os.isatty(1) else 150)
    load = os.getloadavg()[0]
    if load > 0.5:
        console.print(f"[bold red]warning:[/] load average {load:.2f} > 0.5: not fit to publish")
    torch.set_num_threads(args.threads)
    from moss_core.data.synthetic import write_synthetic

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = write_synthetic(work / "data", modalities=("tactile", "torque"), episodes=20, length=100, env_dim=12)
        for recipe in args.recipes.split(","):
            for world in (1,) if args.no_ddp else (1, 2):
                rows.append(throughput(recipe, data, work, args.steps, args.threads, world))
    t = Table(title=f"samples/s (CPU, {args.threads} thread(s) per process, load {load:.2f} at start)")
    for col in ("recipe", "processes", "batch/process", "stage 1", "stage 2"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(r["recipe"], str(r["processes"]), str(r["batch_per_process"]),
                  f"{r['stage1_samples_per_s']:.1f}", f"{r['stage2_samples_per_s']:.1f}")
    console.print(t)

    memory = []
    if not args.no_memory:
        size = "small" if args.quick else "full"
        for expert in ("gr00t_n15", "pi0"):
            for stage in ("stage1", "stage2"):
                memory.append(step_memory(expert, size, 32, stage, "meta"))
                if torch.cuda.is_available():
                    try:
                        memory[-1]["measured_peak"] = step_memory(expert, size, 32, stage, "cuda")["measured_peak"]
                    except torch.OutOfMemoryError:
                        memory[-1]["measured_peak"] = "out of memory"
                    torch.cuda.empty_cache()
        m = Table(title=f"memory of one training step, batch 32, {size} size, fp32 (GiB; counted on meta)")
        for col in ("expert", "stage", "params", "grads", "AdamW", "activations", "total", "measured (GPU)"):
            m.add_column(col, justify="right")
        for r in memory:
            peak = r["measured_peak"]
            m.add_row(r["expert"], r["stage"], *(f"{r[k] / GiB:.2f}" for k in ("params", "grads", "adamw", "activations",
                                                                              "total")),
                      "-" if peak is None else peak if isinstance(peak, str) else f"{peak / GiB:.2f}")
        console.print(m)
    atomic_write_json(args.out, {"threads": args.threads, "load_average": load, "torch": torch.__version__,
                                 "throughput": rows, "memory": memory})
    console.print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
