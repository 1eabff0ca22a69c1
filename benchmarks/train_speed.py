"""Training throughput of the CPU sim recipes: steps/s per stage at the recipe's batch size.

    python benchmarks/train_speed.py [--recipes sim_gr00t_small,sim_pi0_small] [--steps 30]
                                     [--threads 1] [--out benchmarks/results/train_speed.json]

Builds a synthetic robosuite_panda dataset (tactile 30-d + torque 7-d + 12-d environment
state), runs each recipe for a few steps of each stage through the real runner
(``moss_core.recipe.train``, checkpoints off until the end) and reads steps/s back from
metrics.jsonl, skipping the first logged interval (warm-up).  Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import load_recipe, train


def measure(recipe: str, data: Path, steps: int, work: Path, threads: int) -> dict:
    rec = load_recipe(recipe)
    ov = [f"stage1.steps={steps}", f"stage2.steps={steps}", "log_every=5", f"checkpoint_every={10 * steps}",
          f"cpu_threads={threads}"]
    t0 = time.perf_counter()
    run = train(recipe, data, work / recipe, ov)
    wall = time.perf_counter() - t0
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    out = {"recipe": recipe, "expert": rec.expert, "batch_size": rec.batch_size, "wall_s": wall}
    for stage in ("stage1", "stage2"):
        rates = [m["steps_per_s"] for m in lines if m["stage"] == stage][1:]  # drop the warm-up interval
        out[stage] = sum(rates) / len(rates) if rates else float("nan")
        out[f"{stage}_planned_steps"] = getattr(rec, stage).steps
    out["recipe_minutes"] = (out["stage1_planned_steps"] / out["stage1"] + out["stage2_planned_steps"] / out["stage2"]) / 60
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default="sim_gr00t_small,sim_pi0_small")
    ap.add_argument("--steps", type=int, default=30, help="steps measured per stage")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest on 2 shared cores)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/train_speed.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = write_synthetic(work / "data", modalities=("tactile", "torque"), episodes=20, length=100, env_dim=12)
        rows = [measure(r, data, args.steps, work, args.threads) for r in args.recipes.split(",")]
    table = Table(title=f"moss train speed (CPU, {args.threads} thread(s), torch {torch.__version__})")
    for col in ("recipe", "expert", "batch", "stage 1 steps/s", "stage 2 steps/s", "full recipe (min)"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["recipe"], r["expert"], str(r["batch_size"]), f"{r['stage1']:.2f}", f"{r['stage2']:.2f}",
                      f"{r['recipe_minutes']:.1f}")
    Console().print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"threads": args.threads, "torch": torch.__version__, "rows": rows}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
