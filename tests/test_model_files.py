"""The one loader of the moss model format: a `moss build --out` folder, a run checkpoint and a
run folder all load through moss_core.model_files, strictly, with errors that name the file."""

from __future__ import annotations

import pytest
import torch

from moss_core.builder import build_policy
from moss_core.io import CheckpointError
from moss_core.model_files import load_model, load_parts, read_config, save_model
from moss_core.recipe import checkpoint as ckpt


def small(seed: int, modalities=("torque",)):
    torch.manual_seed(seed)
    return build_policy("robosuite_panda", list(modalities), expert="gr00t_n15", backbone_kwargs={"env_dim": 3})


def same_weights(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_saved_folder_run_checkpoint_and_run_dir_load_alike(tmp_path):
    model = small(0)
    save_model(model, tmp_path / "built")
    run = tmp_path / "run"
    config = {"model": model.config.to_dict(), "recipe": {"seed": 0}}
    ckpt.write_checkpoint(run, "step-000002", model.state_dict(), config, None)
    for where in (tmp_path / "built", tmp_path / "built" / "config.json", run / "checkpoints" / "step-000002", run):
        again = load_model(where)
        assert same_weights(model, again), where
        assert read_config(where) == model.config
    other = small(1)
    ckpt.write_checkpoint(run, "final", other.state_dict(), {"model": other.config.to_dict()}, None)
    assert same_weights(load_model(run), other)  # a run dir means its final/


def test_mismatch_and_absence_name_the_file(tmp_path):
    save_model(small(0, ("torque",)), tmp_path / "a")
    wrong = small(0, ("tactile", "torque"))  # a stream more than the config says
    save_model(wrong, tmp_path / "b")
    (tmp_path / "b" / "config.json").write_text((tmp_path / "a" / "config.json").read_text())
    with pytest.raises(CheckpointError, match=r"b/model.safetensors does not match its config.*unexpected \['streams.tactile"):
        load_model(tmp_path / "b")
    with pytest.raises(CheckpointError, match=r"nowhere holds no checkpoint"):
        load_model(tmp_path / "nowhere")


def test_load_parts_takes_only_the_named_prefixes(tmp_path):
    donor, model = small(0), small(1)
    save_model(donor, tmp_path / "donor")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    keys = load_parts(model, tmp_path / "donor", ("expert.", "backbone."))
    assert keys and all(k.startswith(("expert.", "backbone.")) for k in keys)
    after, given = model.state_dict(), donor.state_dict()
    for k in after:
        expect = given[k] if k.startswith(("expert.", "backbone.")) else before[k]
        assert torch.equal(after[k], expect), k
    assert any(not torch.equal(before[k], given[k]) for k in keys)  # the load changed something
    bigger = build_policy("robosuite_panda", ["torque"], expert="gr00t_n15", backbone_kwargs={"env_dim": 5})
    with pytest.raises(CheckpointError, match=r"has shape .* this model .*different expert size or embodiment"):
        load_parts(bigger, tmp_path / "donor", ("expert.", "backbone."))
