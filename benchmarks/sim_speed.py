"""Env control steps per second of each sim task, one process and N worker processes.

    python benchmarks/sim_speed.py [--episodes 4] [--workers 2] [--tasks SortByWeight ...]

Each episode is driven by the scripted expert (its cost is negligible next to robosuite's);
steps/s counts control steps (20 Hz) over wall time, env construction excluded.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time


def _episodes(task: str, seeds: list[int]) -> tuple[int, float]:
    from moss_plugins.sim.env import MossSimEnv
    from moss_plugins.sim.demonstrators import run_expert

    env = MossSimEnv(task)
    t0 = time.perf_counter()
    steps = sum(run_expert(env, seed=s)["steps"] for s in seeds)
    dt = time.perf_counter() - t0
    env.close()
    return steps, dt


def main() -> None:
    from moss_plugins.sim.tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=4, help="episodes per process")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--tasks", nargs="*", default=list(TASKS))
    args = p.parse_args()
    print(f"{'task':<14} {'1 process':>12} {f'{args.workers} workers':>12}   (control steps / s)")
    for task in args.tasks:
        steps, dt = _episodes(task, list(range(args.episodes)))
        single = steps / dt
        ctx = mp.get_context("spawn")
        with ctx.Pool(args.workers) as pool:
            jobs = [(task, list(range(w * args.episodes, (w + 1) * args.episodes))) for w in range(args.workers)]
            results = pool.starmap(_episodes, jobs)
        # workers run side by side: total steps over the slowest worker's wall time
        multi = sum(s for s, _ in results) / max(d for _, d in results)
        print(f"{task:<14} {single:>12.0f} {multi:>12.0f}", flush=True)


if __name__ == "__main__":
    main()
