"""Post-hoc, after sim_two_tasks: where FragileGrasp's multi-task bases lose to the single-task one,
by egg size, and among the touched eggs by the offset along the pads and the grip target
(docs/simulation.md, round 9).  Reads pose.py's JSONs and the experiments' evaluation JSONs.

    python docs/results/two_tasks/small_eggs.py

Not pre-registered: it was written after the two-task result, to look, not to decide."""

import json
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent
GROUPS = {  # label -> (pose.py outputs, evaluation folders); the FragileGrasp bases of each run
    "FragileGrasp alone (sim_fragile)": (["fragile_single/pose_bases.json"], ["fragile_single/evaluations"]),
    "three tasks, decisive recipe on all 120 (three_norm/first_run)": (["three_norm/first_run/pose_bases.json"],
                                                                       ["three_norm/first_run/evaluations"]),
    "three tasks, 3x pretraining (sim_three_long)": (["three_long/pose_bases.json"], ["three_long/evaluations"]),
    "three tasks, FragileGrasp's offset statistics (sim_three_norm)": (["three_norm/pose_bases.json"],
                                                                       ["three_norm/evaluations"]),
    "two tasks (sim_two_tasks)": (["two_tasks/pose_bases.json"], ["two_tasks/evaluations"]),
    # the two wide runs added as they finished (both pre-registered before this script existed)
    "three tasks, twice as wide (sim_three_wide)": (["three_wide/pose_bases.json"], ["three_wide/evaluations"]),
    "three tasks, twice as wide, pooled statistics (sim_three_wide_pooled)": (["three_wide_pooled/pose_bases.json"],
                                                                              ["three_wide_pooled/evaluations"]),
    "three tasks, twice as wide, offset and gripper statistics (sim_three_grip)": (["three_grip/pose_bases.json"],
                                                                                   ["three_grip/evaluations"]),
    # round 10's runs, both pre-registered (recipes/sim_three_repeat.toml, sim_three_more.toml)
    "three tasks, wide, FragileGrasp drawn 2x (sim_three_repeat fg2)": (["three_repeat/pose_fg2.json"],
                                                                        ["three_repeat/evaluations"], "base_fg2"),
    "three tasks, wide, FragileGrasp drawn 3x (sim_three_repeat fg3)": (["three_repeat/pose_fg3.json"],
                                                                        ["three_repeat/evaluations"], "base_fg3"),
    "three tasks, wide, 240 FragileGrasp demonstrations (sim_three_more)": (["three_more/pose_bases.json"],
                                                                            ["three_more/evaluations"]),
}
ROW = "base"  # the evaluated row of a group that names none


def episodes(paths):
    return [e for p in paths for eps in json.loads((RESULTS / p).read_text()).values() for e in eps]


def held(rows):
    return f"{sum(r['success'] for r in rows)}/{len(rows)}"


print("100 evaluation episodes per base and seed (seeds 400000+), three bases per run: held small / large eggs")
for label, (_, folders, *named) in GROUPS.items():
    row = named[0] if named else ROW
    rows = [e for f in folders for p in sorted((RESULTS / f).glob(f"{row}__s*__FragileGrasp.json"))
            for e in json.loads(p.read_text())["per_episode"]]
    if not rows:
        continue  # a run not committed yet
    small = [r for r in rows if not r["hidden"]["large"]]
    large = [r for r in rows if r["hidden"]["large"]]
    fails = Counter(r["failure"] for r in small if not r["success"])
    print(f"  {label:66s} small {held(small):8s} large {held(large):8s} small eggs lost to {dict(fails)}")

print("\npose.py, 40 episodes per base (seeds 400000-400039): touched eggs, held by |dy| and by grip target")
for label, (poses, *_) in GROUPS.items():
    if not all((RESULTS / p).exists() for p in poses):
        continue
    rows = episodes(poses)
    for size, name in ((0, "small"), (1, "large")):
        touched = [r for r in rows if r["large"] == size and r["touched"]]
        near = [r for r in touched if abs(r["dy"]) < 0.002]
        far = [r for r in touched if abs(r["dy"]) >= 0.002]
        tight = [r for r in touched if r["ctrl"] <= 0.0185]
        loose = [r for r in touched if r["ctrl"] > 0.0185]
        print(f"  {label[:40]:40s} {name}: touched {len(touched):3d}  |dy| < 2 mm {held(near):7s} >= 2 mm {held(far):7s}"
              f"  grip <= 18.5 mm {held(tight):7s} > 18.5 mm {held(loose):7s}")

print("\npose.py, touched small eggs, held by grip target and offset together")
for label, (poses, *_) in GROUPS.items():
    if not all((RESULTS / p).exists() for p in poses):
        continue
    small = [r for r in episodes(poses) if r["large"] == 0 and r["touched"]]
    cells = []
    for grip, tight in (("<= 18.5 mm", True), ("> 18.5 mm", False)):
        for off, near in (("< 2 mm", True), (">= 2 mm", False)):
            rows = [r for r in small if (r["ctrl"] <= 0.0185) == tight and (abs(r["dy"]) < 0.002) == near]
            cells.append(f"grip {grip}, |dy| {off}: {held(rows):6s}")
    print(f"  {label[:40]:40s} " + "  ".join(cells))
