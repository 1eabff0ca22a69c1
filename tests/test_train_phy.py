"""Stage 1 learns physics: on signals whose future is a known function of their past (per-episode
sinusoids, m_{t+1} = 2 cos(omega) m_t - m_{t-1}), L_phy falls well below its start."""

from __future__ import annotations

import json

import numpy as np

from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import train



def test_stage1_phy_loss_falls(tmp_path):
    data = write_synthetic(tmp_path / "syn", modalities=("torque",), episodes=8, length=40, seed=1)
    run = train("sim_pi0_small", data, tmp_path / "run",
                ["expert_overrides={horizon = 8}", "modalities=[\"torque\"]", "batch_size=16", "log_every=1",
                 "checkpoint_every=1000", "stage1.steps=150", "stage1.lr=3e-3", "stage1.warmup=10",
                 "stage2.steps=0", "modality_dropout=0.0"], max_steps=150)
    phy = np.array([json.loads(x)["phy"] for x in (run / "metrics.jsonl").read_text().splitlines()])
    start, end = phy[:10].mean(), phy[-20:].mean()
    assert end < 0.35 * start, (start, end)
