"""When, in training, does a seed's expert come to use (or to ignore) its tactile stream?

Retrains an experiment's fine-tune with the same recipe, data and pretraining, keeping a checkpoint
every 100 steps (stage 1 ends at 400, stage 2 at 1500), checks that its final weights equal the
run's own bit for bit (checkpoints do not touch the training draws), and scores every checkpoint
with offline.py (mean |grip(live) - grip(tactile dead)| on the large cups after the touch; the
threshold calibrated there is 0.0815).

    python docs/results/stream_use/trace.py RUN_DIR OUT_DIR      # RUN_DIR: e.g. RUN/runs/moss_tactile_s1

Written and committed before it ran, after offline.py's test (docs/simulation.md, round 7): a
trace, not a test; everything it prints is reported."""

import json
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from moss_core.recipe import train
from moss_core.recipe.schema import recipe_from_dict

run, out = Path(sys.argv[1]), Path(sys.argv[2])
saved = json.loads((run / "run.json").read_text())
recipe = recipe_from_dict(saved["recipe"])
recipe.checkpoint_every, recipe.checkpoint_keep = 100, 100
data = saved["data"]["root"]
if not (out / "final").exists():
    train(recipe, data, out)
ours, theirs = load_file(str(out / "final/model.safetensors")), load_file(str(run / "final/model.safetensors"))
same = ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
print(f"{out}: final weights {'equal' if same else 'DIFFER from'} {run}/final", flush=True)
checkpoints = sorted((out / "checkpoints").iterdir())
subprocess.run([sys.executable, str(Path(__file__).with_name("offline.py")), data, *map(str, checkpoints)],
               check=True)
