"""Per-chunk inference latency of MoSS against the bare expert, measured side by side.

    python benchmarks/inference_latency.py [--threads 2] [--repeats 5] [--full]

Prints, for each expert: the bare expert, MoSS with one and with two streams, and (pi0)
sampling with and without the cached VLM-prefix K/V, as milliseconds per action chunk and
as ratios to the bare expert measured in the same run.  --full adds the real-size GR00T
N1.5 head (slow on a CPU: seconds per chunk).
"""

from __future__ import annotations

import argparse
import time

import torch
from rich.console import Console
from rich.table import Table

from moss_core.builder import build_policy, example_batch


def time_chunk(model, batch, repeats: int, **kw) -> float:
    model.sample(batch, **kw)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.sample(batch, **kw)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--full", action="store_true", help="also time the full-size gr00t_n15 head")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = [("gr00t_n15", "small"), ("pi0", "small")] + ([("gr00t_n15", "full")] if args.full else [])
    table = Table(title=f"ms per action chunk (batch 1, {args.threads} threads, best of {args.repeats})")
    for col in ("expert", "size", "configuration", "ms/chunk", "x bare"):
        table.add_column(col, justify="right" if col in ("ms/chunk", "x bare") else "left")
    for expert, size in cases:
        rows = []
        for label, mods in (("bare expert", []), ("MoSS + tactile", ["tactile"]), ("MoSS + tactile + torque", ["tactile", "torque"])):
            torch.manual_seed(0)
            model = build_policy("robosuite_panda", mods, expert=expert, size=size, backbone_kwargs={"env_dim": 12}).eval()
            batch = example_batch(model, 1, generator=torch.Generator().manual_seed(0))
            rows.append((label, time_chunk(model, batch, args.repeats)))
            if expert == "pi0" and len(mods) == 2:
                rows.append(("  same, prefix K/V recomputed each step", time_chunk(model, batch, args.repeats, cache_static=False)))
        bare = rows[0][1]
        for label, ms in rows:
            table.add_row(expert, size, label, f"{ms:.1f}", f"{ms / bare:.2f}")
    Console().print(table)


if __name__ == "__main__":
    main()
