"""Stage 1 learns physics: on signals whose future is a known function of their past (per-episode
sinusoids, m_{t+1} = 2 cos(omega) m_t - m_{t-1}), L_phy falls well below its start."""

from __future__ import annotations

import json

import numpy as np
import pytest

from moss_core.data.synthetic import write_synthetic
from moss_core.recipe import train


def stage1_phy(tmp_path, steps: int, warmup: int) -> np.ndarray:
    """L_phy per stage-1 step of the small pi0 recipe on the sinusoid data: [steps]."""
    data = write_synthetic(tmp_path / "syn", modalities=("torque",), episodes=8, length=40, seed=1)
    run = train("sim_pi0_small", data, tmp_path / "run",
                ["expert_overrides={horizon = 8}", "modalities=[\"torque\"]", "batch_size=16", "log_every=1",
                 "checkpoint_every=1000", f"stage1.steps={steps}", "stage1.lr=3e-3", f"stage1.warmup={warmup}",
                 "stage2.steps=0", "modality_dropout=0.0"], max_steps=steps)
    return np.array([json.loads(x)["phy"] for x in (run / "metrics.jsonl").read_text().splitlines()])


def test_stage1_phy_loss_starts_falling(tmp_path):
    """The inner-loop check: 30 steps already move L_phy down (a frozen or detached stream stays at ~1x)."""
    phy = stage1_phy(tmp_path, steps=30, warmup=5)
    assert phy[-5:].mean() < 0.9 * phy[:5].mean(), phy


@pytest.mark.slow  # 150 training steps
def test_stage1_phy_loss_falls(tmp_path):
    phy = stage1_phy(tmp_path, steps=150, warmup=10)
    start, end = phy[:10].mean(), phy[-20:].mean()
    assert end < 0.35 * start, (start, end)
