"""Starting `moss train` from a released checkpoint (issue 14 items 1, 2, 5, 6): `weights=`
loads the expert with the checkpoint's config, stage 1 leaves it bit-identical, the run
records where the weights came from, the loaders read every config layout and refuse what
they cannot read with one line, and export writes the expert back in its own layout."""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import warnings
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from moss_core.builder import build_policy
from moss_core.cli.app import app
from moss_core.data.synthetic import write_synthetic
from moss_core.experts.gr00t_n15.modeling import GR00T_N15
from moss_core.experts.pi0.modeling import PI0
from moss_core.export import export_expert
from moss_core.io import CheckpointError, checkpoint_digest
from moss_core.model_files import save_model
from moss_core.recipe.checkpoint import read_checkpoint
from tests.reference import gr00t_reference as ref
from tests.test_gr00t_n15 import CFG as REFERENCE_CFG

HORIZON = 4  # unlike the small config's, so the windows must follow the checkpoint
CFG = {**copy.deepcopy(REFERENCE_CFG), "action_horizon": HORIZON}
LEROBOT = "_groot_model."  # LeRobot's GR00T policy key prefix


def write_gr00t(folder, tensors, config) -> str:
    """A released-layout GR00T checkpoint (one file + optional config.json) -> its folder."""
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(folder / "model.safetensors"))
    if config is not None:
        (folder / "config.json").write_text(json.dumps(config))
    return str(folder)


@pytest.fixture(scope="module")
def weights():
    return {LEROBOT + k: v for k, v in ref.random_weights(CFG, seed=3).items()}


@pytest.fixture(scope="module")
def gr00t_ckpt(weights, tmp_path_factory):
    return write_gr00t(tmp_path_factory.mktemp("gr00t"), weights, {"model_type": "gr00t_n1_5", "action_head_cfg": CFG})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("data") / "ds", modalities=("tactile", "torque"), episodes=2,
                           length=12)


def expert_tensors(state: dict) -> dict:
    return {k[len("expert."):]: v for k, v in state.items() if k.startswith("expert.")}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, v in a.items():
        assert torch.equal(v, b[k]), k


# -- item 1 / 5: train from a released checkpoint ------------------------------------------------
def test_train_from_released_gr00t_stage1_keeps_expert_bit_identical(gr00t_ckpt, weights, dataset, tmp_path):
    out = tmp_path / "run"
    res = CliRunner().invoke(app, [
        "train", "sim_gr00t_small", "--data", str(dataset), "--out", str(out), "-q", f"weights={gr00t_ckpt}",
        'embodiment=""', "batch_size=2", "log_every=1", "stage1.steps=2", "stage2.steps=1", "checkpoint_every=1",
        "checkpoint_keep=3", "modality_dropout=0.0",
    ])
    assert res.exit_code == 0, res.output
    run = json.loads((out / "run.json").read_text())
    assert run["weights"]["path"] == str(Path(gr00t_ckpt).resolve())
    assert run["weights"]["sha256"] == checkpoint_digest(gr00t_ckpt)
    assert run["weights"]["layout"] == {"prefix": LEROBOT + "action_head."}
    assert run["recipe"]["embodiment"] == "robosuite_panda"  # from the dataset's robot_type
    model_cfg = run["model"]
    assert model_cfg["horizon"] == HORIZON  # windows follow the checkpoint's horizon
    assert model_cfg["expert_overrides"]["cond_dim"] == CFG["backbone_embedding_dim"]
    released = {k[len(LEROBOT + "action_head."):]: v for k, v in weights.items()}
    after1, cfg1, _ = read_checkpoint(out / "checkpoints" / "step-000002")
    assert cfg1["train"]["stage"] == "stage1"
    assert_same(expert_tensors(after1), released)  # stage 1: the loaded expert untouched, bit for bit
    first, _, _ = read_checkpoint(out / "checkpoints" / "step-000001")
    streams = [k for k in after1 if k.startswith("streams.")]
    assert streams and any(not torch.equal(first[k], after1[k]) for k in streams)  # the streams did train
    final, _, _ = read_checkpoint(out)
    assert any(not torch.equal(final["expert." + k], v) for k, v in released.items())  # stage 2 trains it

    # export: the trained expert back in the layout it came from, loadable bit for bit
    exported = export_expert(out, tmp_path / "export")
    keys = load_file(str(exported / "model.safetensors")).keys()
    assert keys == weights.keys()  # LeRobot's prefix kept
    again, report = GR00T_N15.from_checkpoint(exported, dtype=None)
    assert report.config_source == "config.json" and report.config_layout == "isaac-gr00t"
    assert_same(again.state_dict(), expert_tensors(final))
    res = CliRunner().invoke(app, ["export", str(out), "--out", str(tmp_path / "cli_export")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "cli_export" / "config.json").is_file()


def test_pi0_export_round_trip(tmp_path):
    torch.manual_seed(0)
    PI0.from_size("small", horizon=6).save_checkpoint(tmp_path / "pi0", layout="language_model_model")
    model = build_policy("robosuite_panda", ["torque"], expert="pi0", weights=tmp_path / "pi0",
                         backbone_kwargs={"env_dim": 6})
    with torch.no_grad():
        for p in model.expert.parameters():
            p.add_(0.01)  # as if fine-tuned
    save_model(model, tmp_path / "moss")
    (tmp_path / "moss" / "config.json").write_text(json.dumps(
        {"model": model.config.to_dict(), "weights": model.weights_source}))
    out = export_expert(tmp_path / "moss", tmp_path / "export")
    again, report = PI0.from_checkpoint(out)
    assert report.layout == "language_model_model" and again.config.horizon == 6
    assert_same(again.state_dict(), model.expert.state_dict())


# -- item 2: config layouts, heads, eval mode, overrides ---------------------------------------
def layouts():
    flat = {"model_type": "gr00t_n1_5", **CFG}
    lerobot = {"type": "groot", "chunk_size": HORIZON, "max_state_dim": CFG["max_state_dim"],
               "max_action_dim": CFG["action_dim"], "action_head_cfg": {k: v for k, v in CFG.items()
                                                                          if k != "action_horizon"}}
    return {"isaac-gr00t": {"action_head_cfg": CFG}, "flat": flat, "lerobot": lerobot}


@pytest.mark.parametrize("layout", sorted(layouts()))
def test_every_config_layout_gives_the_same_config(layout, weights, tmp_path):
    folder = write_gr00t(tmp_path / layout, weights, layouts()[layout])
    expert, report = GR00T_N15.from_checkpoint(folder)
    assert report.config_source == "config.json" and report.config_layout == layout
    base, _ = GR00T_N15.from_checkpoint(write_gr00t(tmp_path / "base", weights, {"action_head_cfg": CFG}))
    assert expert.config == base.config
    assert (expert.config.horizon, expert.config.num_heads, expert.config.head_dim) == (HORIZON, 4, 8)
    assert not expert.training and not any(m.training for m in expert.modules())  # ready for inference


def test_present_config_json_is_never_ignored(weights, tmp_path):
    folder = write_gr00t(tmp_path / "odd", weights, {"architectures": ["Something"], "hidden_act": "gelu"})
    with pytest.raises(CheckpointError, match=r"not a GR00T N1.5 config.*top-level keys: architectures, hidden_act"):
        GR00T_N15.read_checkpoint(folder)


def test_ambiguous_head_split_is_refused_naming_the_candidates(weights, tmp_path):
    folder = write_gr00t(tmp_path / "bare", weights, None)  # no config.json: heads not visible in shapes
    with pytest.raises(CheckpointError, match=r"DiT width .* 32 splits into heads ambiguously .*8x4, 4x8, 2x16, 1x32"):
        GR00T_N15.read_checkpoint(folder)
    cfg, _, _ = GR00T_N15.read_checkpoint(folder, head_dim=8, vl_head_dim=12)
    assert (cfg.num_heads, cfg.vl_heads) == (4, 2)


def test_expert_overrides_with_weights(gr00t_ckpt, tmp_path):
    model = build_policy("robosuite_panda", ["torque"], weights=gr00t_ckpt, expert_overrides={"mask_vl_padding": False},
                         backbone_kwargs={"env_dim": 6})
    assert model.expert.config.mask_vl_padding is False
    assert model.config.expert_overrides["mask_vl_padding"] is False  # recorded, so a reload rebuilds it
    assert model.backbone is not None and model.expert.config.cond_dim == CFG["backbone_embedding_dim"]
    with pytest.raises(ValueError, match="unknown gr00t_n15 config field.*mask_vl_paddin"):
        build_policy("robosuite_panda", ["torque"], weights=gr00t_ckpt, expert_overrides={"mask_vl_paddin": False})
    res = CliRunner().invoke(app, ["build", "--embodiment", "robosuite_panda", "--modalities", "torque",
                                   "--weights", gr00t_ckpt, "--expert-override", "mask_vl_padding=false",
                                   "--out", str(tmp_path / "m")])
    assert res.exit_code == 0, res.output
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["expert_overrides"]["mask_vl_padding"] is False


# -- must show: bad input, one line naming the tensor or field, exit 2 --------------------------
def bad_checkpoints(weights, tmp_path):
    short = {k[len(LEROBOT):]: v for k, v in weights.items()}
    missing = {k: v for k, v in short.items() if k != "action_head.model.transformer_blocks.1.attn1.to_v.bias"}
    shape = {**short, "action_head.action_encoder.W3.W": torch.zeros(3, 32, 31)}
    torch.manual_seed(0)
    PI0.from_size("small").save_checkpoint(tmp_path / "pi0")
    return {
        "other architecture": (str(tmp_path / "pi0"), r"no 'action_head\.\*' tensors .*GR00T N1\.5"),
        "missing tensor": (write_gr00t(tmp_path / "m", missing, {"action_head_cfg": CFG}),
                           r"missing: action_head\.model\.transformer_blocks\.1\.attn1\.to_v\.bias"),
        "shape mismatch": (write_gr00t(tmp_path / "s", shape, {"action_head_cfg": CFG}),
                           r"action_head\.action_encoder\.W3\.W: checkpoint shape \[3, 32, 31\]"),
        "ambiguous heads": (write_gr00t(tmp_path / "h", short, None), r"splits into heads ambiguously"),
    }


def test_bad_checkpoints_fail_in_one_line_with_exit_2(weights, dataset, tmp_path, moss_cli):
    for what, (path, pattern) in bad_checkpoints(weights, tmp_path).items():
        r = moss_cli("build", "--embodiment", "robosuite_panda", "--modalities", "torque", "--weights", path)
        assert r.returncode == 2, (what, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (what, r.stderr)
        assert re.search(pattern, lines[0]), (what, lines[0])
    res = CliRunner().invoke(app, ["train", "sim_gr00t_small", "--data", str(dataset), "--out", str(tmp_path / "r"),
                                   f"weights={bad_checkpoints(weights, tmp_path / 'again')['missing tensor'][0]}"])
    assert res.exit_code == 2 and "to_v.bias" in res.output and not (tmp_path / "r").exists()


# -- item 6: safetensors only ------------------------------------------------------------------
@pytest.mark.parametrize("name", ["pytorch_model.bin", "model.pt", "model.pth"])
def test_pickle_checkpoints_are_refused_with_how_to_convert(name, tmp_path):
    torch.save({"w": torch.zeros(2)}, tmp_path / name)
    for path in (tmp_path / name, tmp_path):  # the file, or a folder holding only it
        with pytest.raises(CheckpointError, match=r"pickle checkpoint.*safetensors only.*save_file\(torch\.load"):
            GR00T_N15.read_checkpoint(path)


# -- item 5: embodiment from the dataset's robot_type ---------------------------------------------
def test_embodiment_follows_robot_type_and_an_explicit_one_warns(dataset):
    from moss_core.recipe.runner import embodiment_for_data
    from moss_core.recipe.schema import RecipeError

    assert embodiment_for_data("", "robosuite_panda", dataset) == "robosuite_panda"
    with pytest.warns(UserWarning, match="'franka'.*robot_type 'robosuite_panda'"):
        assert embodiment_for_data("franka", "robosuite_panda", dataset) == "franka"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert embodiment_for_data("franka", "franka", dataset) == "franka"
    with pytest.raises(RecipeError, match="robot_type 'koch'.*no registered embodiment.*robosuite_panda"):
        embodiment_for_data("", "koch", dataset)


def test_pi0_ambiguous_kv_split_is_refused(tmp_path):
    from moss_core.experts.pi0.config import GemmaConfig

    torch.manual_seed(0)
    small = PI0.from_size("small")
    split = dict(depth=1, mlp_dim=32, num_heads=2, num_kv_heads=2, head_dim=256)  # two kv heads of 256
    expert = PI0(dataclasses.replace(small.config, prefix=GemmaConfig(width=64, **split),
                                     expert=GemmaConfig(width=48, **split)))
    expert.save_checkpoint(tmp_path / "ckpt")
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    del config["moss_gemma"]  # what the shapes alone say: k_proj has 512 rows
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=r"k_proj rows 512 split ambiguously .*1x512 or 2x256"):
        PI0.from_checkpoint(tmp_path / "ckpt")
    again, _ = PI0.from_checkpoint(tmp_path / "ckpt", head_dim=256)
    assert again.config.expert.num_kv_heads == 2
