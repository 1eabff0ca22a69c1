"""GFLOP/s of one matmul by the number of rows it multiplies: why a full-size stream costs more per
FLOP than the expert at batch 1 on CPU.

    python benchmarks/gemm_rows.py [--threads 2] [--rounds 100]

At full size a GR00T N1.5 stream runs its blocks over 32 tokens (16 past + 16 future frames), the
expert's action part over 49; D = 1536, the MLP 4D, Q/K/V 3D.  Each product is timed alone,
every case once per round in a shuffled order (median of ``--rounds``, after warm-up), and
reported as GFLOP/s and as GB/s of weights read.
"""

from __future__ import annotations

import argparse
import random
import statistics
import time

import torch

D = 1536
SHAPES = (("MLP up", D, 4 * D), ("MLP down", 4 * D, D), ("Q/K/V", D, 3 * D))
ROWS = (("stream", 32), ("expert", 49))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = []
    for label, k, n in SHAPES:
        w = torch.randn(k, n)
        for who, m in ROWS:
            cases.append((label, who, m, k, n, torch.randn(m, k), w, []))
    for *_, x, w, _times in cases:  # warm-up
        for _ in range(5):
            x @ w
    rng = random.Random(0)
    for _ in range(args.rounds):  # interleaved: every case once per round, shuffled
        for label, who, m, k, n, x, w, times in rng.sample(cases, len(cases)):
            t0 = time.perf_counter()
            x @ w
            times.append(time.perf_counter() - t0)
    print(f"{args.threads} threads, median of {args.rounds} interleaved rounds")
    print("| shape | rows | ms | GFLOP/s | GB/s of weights |")
    print("|---|---|---|---|---|")
    for label, who, m, k, n, _x, _w, times in cases:
        t = statistics.median(times)
        print(f"| {label} [{m}, {k}] x [{k}, {n}] | {m} ({who}) | {t * 1e3:.2f} | {2 * m * k * n / t / 1e9:.1f} | "
              f"{k * n * 4 / t / 1e9:.1f} |")

if __name__ == "__main__":
    main()
