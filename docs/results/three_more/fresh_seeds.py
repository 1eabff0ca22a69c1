"""Do sim_three_more's margins over item 2's bars hold on seeds it was not measured on?

    python docs/results/three_more/fresh_seeds.py RUN OUT      # RUN: the sim_three_more run folder

sim_three_more's three-task base reached item 2's bars on seeds 400000+ by one episode on
SortByWeight (134 of 300, bar 133) and two on FragileGrasp (135, bar 133); the bars are 90 % of the
blind expert on the same seeds.  Written and committed after that result and before this ran, with
the rule fixed here: the same three checkpoints (RUN/runs/base_s{0,1,2}/final), 100 episodes per
task and seed on seeds 500000-500099 (used by no collection or evaluation before), 8 actions per
chunk as in the experiment; the privileged and blind scripted experts on the same seeds; per task,
item 2 holds on these seeds if the pooled successes reach ceil(0.9 x 3 x the blind expert's).
Also reported: Fisher's exact test against the same checkpoints' result on seeds 400000+.
Writes OUT/<row>__s<seed>__<task>.json, OUT/scripted.json and prints the table."""

from __future__ import annotations

import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from moss_plugins.sim.demonstrators import success_rates
from moss_plugins.sim.experiment.runner import _worker_init, eval_job
from moss_plugins.sim.experiment.stats import fisher_exact, wilson_interval

TASKS = ("SortByWeight", "FragileGrasp", "BoardWipe")
SEED, EPISODES, SEEDS = 500000, 100, (0, 1, 2)
EARLIER = Path(__file__).resolve().parent / "evaluations"  # the same checkpoints on seeds 400000+


def scripted(task: str, blind: bool) -> dict:
    return success_rates(task, EPISODES, seed=SEED, blind=blind)


def main(run: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(2, initializer=_worker_init) as pool:
        refs = {(t, b): pool.submit(scripted, t, b) for t in TASKS for b in (False, True)}
        evals = {(t, s): pool.submit(eval_job, str(run / "runs" / f"base_s{s}" / "final"), t, EPISODES, SEED, 8, "",
                                     str(out / f"base__s{s}__{t}.json")) for t in TASKS for s in SEEDS}
        refs = {k: f.result() for k, f in refs.items()}
        evals = {k: f.result() for k, f in evals.items()}
    (out / "scripted.json").write_text(json.dumps({f"{t} {'blind' if b else 'expert'}": r for (t, b), r in refs.items()},
                                                  indent=2))
    print(f"seeds {SEED}-{SEED + EPISODES - 1}, 100 episodes per task and seed, 8 actions per chunk")
    print("| task | privileged / blind expert | base, seeds 0 / 1 / 2 | pooled (95 % CI) | bar | item 2 | "
          "seeds 400000+ | Fisher p |")
    print("|---|---|---|---|---|---|---|---|")
    for t in TASKS:
        blind, expert = refs[(t, True)]["successes"], refs[(t, False)]["successes"]
        per = [evals[(t, s)]["successes"] for s in SEEDS]
        k, n = sum(per), EPISODES * len(SEEDS)
        bar = math.ceil(0.9 * len(SEEDS) * blind)
        before = sum(json.loads((EARLIER / f"base__s{s}__{t}.json").read_text())["successes"] for s in SEEDS)
        lo, hi = wilson_interval(k, n)
        print(f"| {t} | {expert} / {blind} | {' / '.join(map(str, per))} | {100 * k / n:.1f} % "
              f"({100 * lo:.1f}-{100 * hi:.1f}) | {bar} | {'met' if k >= bar else 'not met'} | {before} | "
              f"{fisher_exact(k, n, before, n):.2g} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
