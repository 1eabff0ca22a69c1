"""Round 10's pre-registered decisions, computed from the committed results (docs/simulation.md).

    python docs/results/three_repeat/decide.py

The rules are the ones in recipes/sim_three_repeat.toml and recipes/sim_three_more.toml, fixed
before either ran; this script was written while sim_three_repeat ran, before any of its results
existed, and reads them from the run folders copied here (three_repeat/, three_more/).  The
references are read from sim_three_wide's committed evaluations, not typed in.

sim_three_repeat holds if base_fg2 or base_fg3 (three seeds pooled) holds more FragileGrasp eggs
than sim_three_wide and more small eggs, each by Fisher's exact test (two-sided) Holm-corrected over
the two bases, p < 0.05.  sim_three_more holds if its base does both at p < 0.05 uncorrected; its
FragileGrasp against base_fg2 is reported.  Item 2's bars per task: 90 % of the blind expert on
seeds 400000+ over 300 episodes (SortByWeight 49, FragileGrasp 49, BoardWipe 33 of 100)."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from moss_plugins.sim.experiment.stats import fisher_exact, holm, wilson_interval

RESULTS = Path(__file__).resolve().parent.parent
TASKS = ("SortByWeight", "FragileGrasp", "BoardWipe")
BARS = {"SortByWeight": 133, "FragileGrasp": 133, "BoardWipe": 90}  # ceil(0.9 * 3 * blind)
TIGHT_M = 0.0185  # a grip target at or under it closes to the expert's small-egg grip (0.018)


def evaluations(run: str, row: str, task: str) -> list[dict]:
    paths = sorted((RESULTS / run / "evaluations").glob(f"{row}__s*__{task}.json"))
    return [e for p in paths for e in json.loads(p.read_text())["per_episode"]]


def held(rows: list[dict]) -> tuple[int, int]:
    return sum(bool(r["success"]) for r in rows), len(rows)


def fragile(run: str, row: str) -> dict[str, tuple[int, int]]:
    rows = evaluations(run, row, "FragileGrasp")
    return {"all": held(rows), "small": held([r for r in rows if not r["hidden"]["large"]])}


def pose(run: str, name: str) -> str:
    path = RESULTS / run / name
    if not path.exists():
        return "pose.py: not run"
    per_base = json.loads(path.read_text()).values()
    small = [r for eps in per_base for r in eps if r["large"] == 0 and r["touched"]]
    tight = sum(r["ctrl"] <= TIGHT_M for r in small)
    dys = [statistics.median(abs(r["dy"]) for r in eps if r["touched"]) * 1000 for eps in per_base]
    return (f"tight grips on touched small eggs {tight}/{len(small)}; median |dy| per base "
            + " / ".join(f"{d:.1f}" for d in dys) + " mm")


def rate(k: int, n: int) -> str:
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} = {100 * k / n:.1f} % ({100 * lo:.1f}-{100 * hi:.1f})"


def item2(run: str, row: str) -> str:
    cells = []
    for task in TASKS:
        k, n = held(evaluations(run, row, task))
        cells.append(f"{task} {k}/{n} {'met' if k >= BARS[task] else 'NOT met'} (bar {BARS[task]})")
    return "; ".join(cells)


ref = fragile("three_wide", "base")
print(f"reference sim_three_wide base: FragileGrasp {rate(*ref['all'])}, small eggs {rate(*ref['small'])}")
print(f"  {pose('three_wide', 'pose_bases.json')}\n")

rows = {"base_fg2": "pose_fg2.json", "base_fg3": "pose_fg3.json"}
if not (RESULTS / "three_repeat" / "evaluations").exists():
    print("sim_three_repeat: not run yet")
else:
    got = {row: fragile("three_repeat", row) for row in rows}
    adjusted = {key: dict(zip(rows, holm([fisher_exact(*got[row][key], *ref[key]) for row in rows])[0]))
                for key in ("all", "small")}
    verdicts = []
    for row, pose_file in rows.items():
        ok = all(got[row][key][0] / got[row][key][1] > ref[key][0] / ref[key][1] and adjusted[key][row] < 0.05
                 for key in ("all", "small"))
        verdicts.append(ok)
        print(f"sim_three_repeat {row}: FragileGrasp {rate(*got[row]['all'])}, Holm p {adjusted['all'][row]:.3g}; "
              f"small eggs {rate(*got[row]['small'])}, Holm p {adjusted['small'][row]:.3g} -> "
              f"{'above the reference on both' if ok else 'not above the reference on both'}")
        print(f"  {pose('three_repeat', pose_file)}")
        print(f"  item 2: {item2('three_repeat', row)}")
    print(f"sim_three_repeat: the hypothesis {'HOLDS' if any(verdicts) else 'does not hold'}\n")

if not (RESULTS / "three_more" / "evaluations").exists():
    print("sim_three_more: not run yet")
else:
    got = fragile("three_more", "base")
    p = {key: fisher_exact(*got[key], *ref[key]) for key in ("all", "small")}
    ok = all(got[key][0] / got[key][1] > ref[key][0] / ref[key][1] and p[key] < 0.05 for key in ("all", "small"))
    print(f"sim_three_more base: FragileGrasp {rate(*got['all'])}, p {p['all']:.3g}; small eggs "
          f"{rate(*got['small'])}, p {p['small']:.3g} -> the hypothesis {'HOLDS' if ok else 'does not hold'}")
    print(f"  {pose('three_more', 'pose_bases.json')}")
    print(f"  item 2: {item2('three_more', 'base')}")
    if (RESULTS / "three_repeat" / "evaluations").exists():
        fg2 = fragile("three_repeat", "base_fg2")
        print(f"  against sim_three_repeat's base_fg2 ({fg2['all'][0]}/{fg2['all'][1]}): p "
              f"{fisher_exact(*got['all'], *fg2['all']):.3g}; small eggs {got['small'][0]}/{got['small'][1]} "
              f"against {fg2['small'][0]}/{fg2['small'][1]}, p {fisher_exact(*got['small'], *fg2['small']):.3g}")
