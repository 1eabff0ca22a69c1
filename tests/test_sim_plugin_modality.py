"""A third-party modality end to end through the `moss` CLI: collect, train, eval and --rerun.

The plugin is a throwaway module (a modality with its own robosuite adapter) registered as its
entry point would register it (``REGISTRY.register(..., package="moss-gap")``; that installed
plugins' entry points are found is test_cli_and_plugins' part), and an embodiment TOML that adds its
sensor to the simulated Panda.  The commands run in this process (``moss_cli``), as the console
script would.  Training is a few steps: this checks plumbing, not learning.
"""

from __future__ import annotations

import importlib
import json
import sys

import pytest

from moss_core.registry import REGISTRY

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


@pytest.fixture
def gap_plugin(tmp_path, monkeypatch):
    """``register(adapter=True)``: (re-)import the plugin module and register its modality as the
    entry point ``gap = moss_gap:gap`` of package moss-gap would."""
    (tmp_path / "plugin").mkdir()
    (tmp_path / "plugin" / "moss_gap.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path / "plugin"))

    def register(adapter: bool = True):
        if adapter:
            monkeypatch.delenv("MOSS_GAP_NO_ADAPTER", raising=False)
        else:
            monkeypatch.setenv("MOSS_GAP_NO_ADAPTER", "1")
        module = importlib.reload(sys.modules["moss_gap"]) if "moss_gap" in sys.modules else importlib.import_module("moss_gap")
        if "gap" in REGISTRY.names("modalities"):
            REGISTRY.unregister("modalities", "gap")
        REGISTRY.register("modalities", "gap", module.gap, package="moss-gap")

    yield register
    if "gap" in REGISTRY.names("modalities"):
        REGISTRY.unregister("modalities", "gap")
    sys.modules.pop("moss_gap", None)


@pytest.mark.slow  # robosuite episodes
def test_plugin_modality_collect_train_eval_rerun(tmp_path, gap_plugin, moss_cli):
    gap_plugin()
    emb = tmp_path / "gap_panda.toml"
    emb.write_text(EMBODIMENT)
    data, run = tmp_path / "data", tmp_path / "run"

    r = moss_cli("collect", "--task", "SortByWeight", "--episodes", "1", "--out", str(data), "--modality", "gap")
    assert r.returncode == 0, r.stderr
    info = json.loads((data / "meta" / "info.json").read_text())
    assert info["features"]["observation.gap"]["shape"] == [4]

    r = moss_cli("train", "sim_gr00t_small", "--data", str(data), "--out", str(run), "-q", f"embodiment={emb}",
                 'modalities=["torque", "gap"]', *TINY)
    assert r.returncode == 0, r.stderr

    out, rrd = tmp_path / "res.json", tmp_path / "ep.rrd"
    r = moss_cli("eval", str(run), "--task", "SortByWeight", "--episodes", "1", "--n-action-steps", "16",
                 "--out", str(out), "--rerun", str(rrd), "--dead", "gap")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert "gap" in res["settings"]["modalities"] and res["settings"]["dead"] == ["gap"]
    assert res["per_episode"][0]["path"] == str(rrd) and rrd.stat().st_size > 0  # recorded while evaluated

    from moss_core.viz.rerun_recording import entities

    assert any(n.startswith("/physical/gap/") for n in entities(rrd))

    # the same checkpoint where the plugin has no robosuite adapter: named, exit 2, nothing run
    gap_plugin(adapter=False)
    r = moss_cli("eval", str(run), "--task", "SortByWeight", "--episodes", "1")
    assert r.returncode == 2, r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "modality 'gap' (package moss-gap" in errors[0] and "'robosuite' sensor adapter" in errors[0]
    assert "Traceback" not in r.stderr
