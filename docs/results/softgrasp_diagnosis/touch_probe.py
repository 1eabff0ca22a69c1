"""Can one frame of what a no-physics policy observes tell that the pads touch, better than the opening alone?

On a collected SoftGrasp dataset (`moss collect` or an experiment's `data/`), the frames of the close
(last command CLOSE, before the lift) are labelled touched / not by tactile (a pad's summed vector
> 1 N).  A small MLP per channel group is trained on two thirds of the episodes and scored on the rest
(balanced accuracy).  The opening alone carries the prior (small cups are touched at smaller openings);
what a group adds to it is a contact cue in the state.  Then the finger speed per opening bin,
touched vs not.

    python docs/results/softgrasp_diagnosis/touch_probe.py RUN/data"""

import glob
import sys

import numpy as np
import pyarrow.parquet as pq
import torch

root = sys.argv[1]
d = pq.read_table(sorted(glob.glob(f"{root}/data/**/*.parquet", recursive=True))[0]).to_pydict()
S, E = np.array(d["observation.state"]), np.array(d["observation.environment_state"])
T, ep = np.array(d["observation.tactile"]), np.array(d["episode_index"])
touch_n = np.linalg.norm(T.reshape(-1, 2, 5, 3).sum(2), axis=-1).max(-1)  # [frames]: the larger pad's |sum|
sel = []
for e in np.unique(ep):
    idx = np.where(ep == e)[0]
    lifted = idx[E[idx, 2] > E[idx[0], 2] + 0.005]
    end = lifted[0] if len(lifted) else idx[-1] + 1
    sel += [i for i in idx if i < end and S[i, 9] == 1.0]
sel = np.array(sel)
X = np.concatenate([S, E], 1)[sel]
X = (X - X.mean(0)) / (X.std(0) + 1e-8)
y = (touch_n[sel] > 1.0).astype(np.float32)
rng = np.random.default_rng(0)
episodes = np.unique(ep[sel])
test = np.isin(ep[sel], rng.choice(episodes, len(episodes) // 3, replace=False))
print(f"{len(sel)} close frames of {len(episodes)} episodes, {y.mean():.0%} touched")
groups = {"opening": [6], "+ finger speeds": [6, 7, 8], "+ eef pose": [6, 0, 1, 2, 3, 4, 5],
          "+ object position": [6, 10, 11, 12], "+ object quaternion": [6, 13, 14, 15, 16],
          "+ eef minus object": [6, 17, 18, 19], "state + environment_state": list(range(20))}
for name, cols in groups.items():
    torch.manual_seed(0)
    x, t = torch.tensor(X[:, cols], dtype=torch.float32), torch.tensor(y)
    net = torch.nn.Sequential(torch.nn.Linear(len(cols), 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
                              torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    train = torch.tensor(~test)
    for _ in range(1500):
        opt.zero_grad()
        torch.nn.functional.binary_cross_entropy_with_logits(net(x[train]).squeeze(-1), t[train]).backward()
        opt.step()
    with torch.no_grad():
        p = (net(x).squeeze(-1) > 0).numpy()
    balanced = 0.5 * ((p[test & (y == 1)] == 1).mean() + (p[test & (y == 0)] == 0).mean())
    print(f"{name:26s} balanced accuracy {balanced:.3f}")
opening, speed = S[sel, 6], np.abs(S[sel, 7:9]).mean(1)
for lo in np.arange(0.036, 0.066, 0.003):
    m = (opening >= lo) & (opening < lo + 0.003)
    a, b = speed[m & (y == 1)], speed[m & (y == 0)]
    if len(a) and len(b):
        print(f"opening {lo * 1e3:.0f}-{(lo + 0.003) * 1e3:.0f} mm: finger speed touched {a.mean():.5f} +- {a.std():.5f} "
              f"(n {len(a)}), not {b.mean():.5f} +- {b.std():.5f} (n {len(b)})")
