"""`moss train`: one-line errors with exit 2 before anything is written, a run, and --resume."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from moss_core.cli.app import app
from moss_core.data.synthetic import write_synthetic

TINY = ["expert_overrides={horizon = 4}", "batch_size=4", "log_every=1", "stage1.steps=1", "stage2.steps=2"]


def test_moss_train_errors_run_and_resume(tmp_path):
    data = write_synthetic(tmp_path / "syn", modalities=("tactile", "torque"), episodes=2, length=10)
    runner, out = CliRunner(), tmp_path / "run"
    bad = runner.invoke(app, ["train", "sim_pi0_small", "--data", str(data), "--out", str(out), "lambda_phyy=0.2"])
    assert bad.exit_code == 2 and "unknown recipe key 'lambda_phyy' (did you mean 'lambda_phy'?)" in bad.output
    assert not out.exists()
    res = runner.invoke(app, ["train", "sim_pi0_small", "--data", str(data), "--out", str(out), "-q", *TINY,
                              "--max-steps", "2"])
    assert res.exit_code == 0, res.output
    assert not (out / "final").exists()
    res = runner.invoke(app, ["train", "--resume", str(out), "-q"])
    assert res.exit_code == 0, res.output
    assert (out / "final" / "model.safetensors").is_file()
    assert [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]
    again = runner.invoke(app, ["train", "sim_pi0_small", "--data", str(data), "--out", str(out)])
    assert again.exit_code == 2 and "already holds a run" in again.output
