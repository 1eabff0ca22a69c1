"""generic.py's scores against the simulation's verdicts, by the rules generic.py fixed before it ran.

    python docs/results/stream_use/generic_analysis.py     (from the repository root or this folder)

The verdicts (uses / ignores its stream) are the simulation's; on all 34 checkpoints they coincide with
offline.py's score against its threshold 0.0815 (calibration.txt 12 of 12, test.txt 22 of 22), which is
how they are read here.  Checkpoints are named by their path under the run folder."""

import itertools
import re
from pathlib import Path

HERE = Path(__file__).parent
OFFLINE_THRESHOLD = 0.0815


def scores(name: str) -> dict[str, float]:
    out = {}
    for line in (HERE / name).read_text().splitlines():
        m = re.match(r"(\S+)/final: .* (\d\.\d+)$", line.strip())
        if m:
            out[m.group(1).split("/runs/cup/")[-1]] = float(m.group(2))
    return out


offline = {**scores("calibration.txt"), **scores("test.txt")}
calibration, test = scores("generic_calibration.txt"), scores("generic_test.txt")
generic = {**calibration, **test}
assert set(offline) == set(generic), set(offline) ^ set(generic)
uses = {k: v > OFFLINE_THRESHOLD for k, v in offline.items()}

users = [generic[k] for k in generic if uses[k]]
ignorers = [generic[k] for k in generic if not uses[k]]
auc = sum((u > i) + 0.5 * (u == i) for u in users for i in ignorers) / (len(users) * len(ignorers))
print(f"{len(users)} use their stream, {len(ignorers)} ignore it; AUC {auc:.3f}; "
      f"users {min(users):.4f}-{max(users):.4f}, ignorers {min(ignorers):.4f}-{max(ignorers):.4f}")

cal_users = [calibration[k] for k in calibration if uses[k]]
cal_ignorers = [calibration[k] for k in calibration if not uses[k]]
threshold = (max(cal_ignorers) + min(cal_users)) / 2
print(f"threshold (calibration midpoint) {threshold:.5f}: agrees with the simulation on "
      f"{sum((calibration[k] > threshold) == uses[k] for k in calibration)} of {len(calibration)} (calibration), "
      f"{sum((test[k] > threshold) == uses[k] for k in test)} of {len(test)} (test)")
for k in sorted(test):
    verdict = "uses" if uses[k] else "ignores"
    print(f"  {k:38s} {test[k]:.4f} {verdict:8s} {'agrees' if (test[k] > threshold) == uses[k] else 'DISAGREES'}")

paper = [f"out6/runs/moss_tactile_s{i}" for i in range(6)] + [f"out8/runs/moss_tactile_s{i}" for i in range(6, 10)]
pairs = [(a, b) for a, b in itertools.combinations(paper, 2) if uses[a] or uses[b]]
for name, score in (("generic.py", generic), ("offline.py", offline)):
    picked = sum(uses[max(pair, key=score.get)] for pair in pairs)
    print(f"the ten paper-faithful seeds, {len(pairs)} pairs with a user: {name}'s higher-scoring seed uses its stream in {picked}")
