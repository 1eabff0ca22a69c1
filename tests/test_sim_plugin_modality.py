"""A third-party modality end to end through the `moss` CLI: collect, train, eval and --rerun.

The plugin is a throwaway package (a modality with its own robosuite adapter) installed (once per
session, conftest's ``plugin_site``) into a target folder the `moss` subprocesses see through PYTHONPATH, and an embodiment TOML that adds its
sensor to the simulated Panda.  Training is a few steps: this checks plumbing, not learning.
"""

from __future__ import annotations

import json

import pytest
from test_cli_and_plugins import run_moss

PLUGIN = """
import os

import numpy as np

from moss_core import ModalitySpec


class GapSensor:
    '''robosuite adapter: eef height over the table and eef-to-object offset (m).'''

    dim = 4

    def __init__(self, env):
        self.env = env

    def reset(self):
        pass

    def read(self):
        pos, _ = self.env.task.object_pose(self.env)
        eef = self.env.eef_pos
        return np.r_[eef[2] - self.env.table_offset[2], pos - eef].astype(np.float32)


# MOSS_GAP_NO_ADAPTER=1 plays a machine where the plugin ships without its simulator adapter
ADAPTERS = {} if os.environ.get("MOSS_GAP_NO_ADAPTER") else {"robosuite": "moss_gap:GapSensor"}
gap = ModalitySpec(name="gap", dim=4, units="m", sensors=ADAPTERS)
"""

EMBODIMENT = """
name = "gap_panda"
family = "robosuite"
fps = 20.0
[action]
dim = 7
kind = "delta_ee_pose"
[state]
dim = 10
[sensors.torque]
dim = 7
[sensors.gap]
dim = 4
"""

TINY = ["expert_overrides={horizon = 4}", "batch_size=4", "stage1.steps=1", "stage2.steps=2", "log_every=1"]


@pytest.mark.slow  # robosuite episodes in four `moss` processes
def test_plugin_modality_collect_train_eval_rerun(tmp_path, plugin_site):
    site = plugin_site("moss-gap", "moss_gap", {"moss.modalities": {"gap": "moss_gap:gap"}}, PLUGIN)
    emb = tmp_path / "gap_panda.toml"
    emb.write_text(EMBODIMENT)
    data, run = tmp_path / "data", tmp_path / "run"

    r = run_moss("collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(data), "--modality", "gap",
                 pythonpath=site)
    assert r.returncode == 0, r.stderr
    assert "[robosuite" not in r.stderr + r.stdout  # quiet by default
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["features"]["observation.gap"]["shape"] == [4]

    r = run_moss("train", "sim_gr00t_small", "--data", str(data), "--out", str(run), "-q", f"embodiment={emb}",
                 'modalities=["torque", "gap"]', *TINY, pythonpath=site)
    assert r.returncode == 0, r.stderr

    out, rrd = tmp_path / "res.json", tmp_path / "ep.rrd"
    r = run_moss("eval", str(run), "--task", "SortByWeight", "--episodes", "1", "--n-action-steps", "16",
                 "--out", str(out), "--rerun", str(rrd), "--dead", "gap", pythonpath=site)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert "gap" in res["settings"]["modalities"] and res["settings"]["dead"] == ["gap"]
    assert res["per_episode"][0]["path"] == str(rrd) and rrd.stat().st_size > 0  # recorded while evaluated

    from moss_core.viz.rerun_recording import entities

    assert any(n.startswith("/physical/gap/") for n in entities(rrd))

    # the same checkpoint where the plugin has no robosuite adapter: named, exit 2, nothing run
    import os

    os.environ["MOSS_GAP_NO_ADAPTER"] = "1"
    try:
        r = run_moss("eval", str(run), "--task", "SortByWeight", "--episodes", "1", pythonpath=site)
    finally:
        del os.environ["MOSS_GAP_NO_ADAPTER"]
    assert r.returncode == 2, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "modality 'gap' (package moss-gap" in errors[0] and "'robosuite' sensor adapter" in errors[0]
    assert "Traceback" not in r.stderr
