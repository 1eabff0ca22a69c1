"""pi0 whole (issue 14): a LeRobot pi0 checkpoint loaded whole is exported whole (expert + vision
tower, projector, token embedding in one ``model.safetensors``) and loads back bit for bit; and
``moss train`` with ``backbone = "paligemma"`` feeds the dataset's camera frames and task strings
to the backbone, in training and in ``predict_action``.  Reduced sizes, random weights, the tiny
SentencePiece model and PaliGemma of tests/test_vlm_paligemma.py (its module fixtures, imported,
are parameters here: hence F811 off for this file)."""
# ruff: noqa: F811

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

if importlib.util.find_spec("transformers") is None:  # imported by the PaliGemma fixture, not at collection
    pytest.skip("the [vlm] extra (transformers) is part of [test]", allow_module_level=True)
pytest.importorskip("sentencepiece", reason="the [vlm] extra (sentencepiece) is part of [test]")

from moss_core.builder import build_policy
from moss_core.cli.app import app
from moss_core.data.synthetic import write_synthetic
from moss_core.experts.pi0 import conversion as pi0_conversion
from moss_core.export import export_expert
from moss_core.io import CheckpointError
from moss_core.model_files import save_model
from moss_core.recipe.checkpoint import read_checkpoint
from moss_core.vlm import conversion
from tests.test_vlm_paligemma import (  # noqa: F401 (module fixtures, used by name)
    CAMERAS,
    MAX_TOKENS,
    VISION,
    checkpoint,
    paligemma,
    tokenizer_model,
)

LM_HEADS = "lm_head"  # the one part of a pi0 checkpoint moss never reads (pi0 never runs the LM heads)


def whole_kwargs(tokenizer_model) -> dict:
    """Backbone options; no ``weights``: build_policy(weights=) gives it the same checkpoint."""
    return {"tokenizer": str(tokenizer_model), "vision": {"num_heads": VISION["num_heads"]}, "cameras": list(CAMERAS),
            "max_tokens": MAX_TOKENS}


def load_whole(folder, tokenizer_model, modalities=("torque",)):
    return build_policy("robosuite_panda", list(modalities), "pi0", "small", "paligemma", weights=folder,
                        backbone_kwargs=whole_kwargs(tokenizer_model))


def loader_keys(model, layout: str) -> set[str]:
    """Every LeRobot key the whole loader reads: the expert's (pi0 conversion) and the backbone's."""
    expert = {pi0_conversion.checkpoint_key(n, layout) for n, _ in model.expert.named_parameters()}
    backbone = {conversion.checkpoint_key(n, layout) for n, _ in model.backbone.named_parameters()}
    assert not expert & backbone
    return expert | backbone


def assert_parts_equal(a, b) -> None:
    """expert.* and backbone.* of two models, bit for bit (streams are not part of a released checkpoint)."""
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if k.startswith(("expert.", "backbone."))]
    assert keys and {k for k in sb if k.startswith(("expert.", "backbone."))} == set(keys)
    for k in keys:
        assert torch.equal(sa[k], sb[k]), k


@pytest.mark.parametrize("max_shard_bytes", [None, 4096])
def test_pi0_whole_export_round_trip(checkpoint, tokenizer_model, tmp_path, max_shard_bytes):
    weights, folder = checkpoint
    model = load_whole(folder, tokenizer_model)
    assert model.config.backbone_kwargs["weights"] == str(folder.resolve())  # the backbone's half, same files
    # loaded whole: of the released checkpoint only the LM heads are left unread
    assert set(model.weights_report.unused) == {"vision_tower", "multi_modal_projector", "embed_tokens", LM_HEADS}
    assert model.backbone.weights_report.loaded == len(conversion.backbone_tensors(model.backbone))
    layout = model.weights_report.layout
    assert loader_keys(model, layout) == {k for k in weights if LM_HEADS not in k}
    with torch.no_grad():  # as if fine-tuned, expert and vision tower both
        for i, p in enumerate(list(model.expert.parameters()) + list(model.backbone.parameters())):
            p.add_(0.01 * (i + 1))
    save_model(model, tmp_path / "moss")
    (tmp_path / "moss" / "config.json").write_text(json.dumps({"model": model.config.to_dict(),
                                                               "weights": model.weights_source}))

    out = export_expert(tmp_path / "moss", tmp_path / "export", max_shard_bytes=max_shard_bytes)
    files = sorted(out.glob("*.safetensors"))
    assert (len(files) > 1) == (max_shard_bytes is not None)  # one file, or one set of shards + index
    exported = {k: v for f in files for k, v in load_file(str(f)).items()}
    # LeRobot's key set, complete: every key the loader reads (expert + vision half), nothing else,
    # which is the released checkpoint's key set but for the LM heads
    assert set(exported) == loader_keys(model, layout) == {k for k in weights if LM_HEADS not in k}
    again = load_whole(out, tokenizer_model)
    assert set(again.weights_report.unused) == {"vision_tower", "multi_modal_projector", "embed_tokens"}
    assert again.backbone.weights_report.loaded == len(conversion.backbone_tensors(model.backbone))
    assert_parts_equal(again, model)  # every tensor the whole loader reads, bit for bit


def test_export_refuses_a_run_without_its_backbone_tensors(checkpoint, tokenizer_model, tmp_path):
    _, folder = checkpoint
    model = load_whole(folder, tokenizer_model)
    from moss_core.model_files import save_state_dict

    (tmp_path / "moss").mkdir()
    save_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("backbone.")},
                    tmp_path / "moss" / "model.safetensors")
    (tmp_path / "moss" / "config.json").write_text(json.dumps({"model": model.config.to_dict()}))
    with pytest.raises(CheckpointError, match="holds no backbone.\\* tensors to export for backbone 'paligemma'"):
        export_expert(tmp_path / "moss", tmp_path / "export")


# -- training with backbone = "paligemma" directly ----------------------------------------------
IMAGES = tuple(f"observation.images.{c}" for c in CAMERAS)


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory):
    """robosuite_panda frames with two cameras (agentview 84x84, wrist 32x32) and two task strings."""
    return write_synthetic(tmp_path_factory.mktemp("cams") / "ds", modalities=("tactile", "torque"), episodes=2,
                           length=6, images=IMAGES)


def train_args(data, out, folder, tokenizer_model, *extra):
    kwargs = (f'backbone_kwargs={{tokenizer = "{tokenizer_model}", vision = {{num_heads = {VISION["num_heads"]}}}, '
              f"max_tokens = {MAX_TOKENS}}}")
    return ["train", "sim_pi0_small", "--data", str(data), "--out", str(out), "-q", 'backbone="paligemma"', kwargs,
            f"weights={folder}", "batch_size=2", "log_every=1", "checkpoint_every=1", "checkpoint_keep=5",
            "modality_dropout=0.0", "stage1.warmup=0", "stage2.warmup=0", *extra]


def released_parts(weights, model) -> dict[str, torch.Tensor]:
    """The model's expert.* / backbone.* names -> the released checkpoint's tensors."""
    layout = model.weights_report.layout
    out = {"expert." + n: weights[pi0_conversion.checkpoint_key(n, layout)] for n, _ in model.expert.named_parameters()}
    out.update({"backbone." + n: weights[conversion.checkpoint_key(n, layout)]
                for n, _ in model.backbone.named_parameters()})
    return out


def test_train_with_paligemma_feeds_frames_and_keeps_stage1_frozen(checkpoint, tokenizer_model, camera_dataset,
                                                                    tmp_path):
    from moss_core.policy import MossPolicy

    weights, folder = checkpoint
    source = Path(shutil.copytree(folder, tmp_path / "released"))  # removed after training, below
    out = tmp_path / "run"
    res = CliRunner().invoke(app, train_args(camera_dataset, out, source, tokenizer_model,
                                             "stage1.steps=2", "stage2.steps=2"))
    assert res.exit_code == 0, res.output
    run = json.loads((out / "run.json").read_text())
    assert run["model"]["backbone"] == "paligemma"
    kwargs = run["model"]["backbone_kwargs"]
    assert kwargs["cameras"] == list(CAMERAS)  # from the dataset's image features
    assert kwargs["weights"] == str(source.resolve())  # the backbone's half came from the same checkpoint
    assert {k: kwargs["vision"][k] for k in VISION} == VISION and kwargs["vocab_size"] == weights[
        conversion.checkpoint_key("embed_tokens.weight", "model_language_model")].shape[0]  # sizes recorded
    shutil.rmtree(source)  # the trained run no longer needs the released checkpoint: it holds every tensor
    assert run["recipe"]["stage2"]["freeze_backbone"] is False  # sim_pi0_small fine-tunes the backbone in stage 2

    reference = load_whole(folder, tokenizer_model, ("tactile", "torque"))
    released = released_parts(weights, reference)
    first, _, _ = read_checkpoint(out / "checkpoints" / "step-000001")
    stage1, cfg1, _ = read_checkpoint(out / "checkpoints" / "step-000002")
    assert cfg1["train"]["stage"] == "stage1"
    for k, v in released.items():  # stage 1: the expert AND the frozen vision tower, bit for bit
        assert torch.equal(stage1[k], v), k
    streams = [k for k in stage1 if k.startswith("streams.")]
    assert any(not torch.equal(first[k], stage1[k]) for k in streams)  # the streams trained on L_phy
    final, _, _ = read_checkpoint(out)
    tower = [k for k in released if k.startswith("backbone.vision_tower.")]
    assert any(not torch.equal(final[k], released[k]) for k in tower)  # stage2.freeze_backbone=false: it trains
    assert any(not torch.equal(final[k], released[k]) for k in released if k.startswith("expert."))

    # predict_action on a fresh observation: the camera frames and the prompt reach the backbone
    policy = MossPolicy.from_checkpoint(out)
    rng = np.random.default_rng(7)
    obs = {"observation.state": rng.normal(size=10).astype(np.float32), "task": "follow the signal",
           "observation.tactile": rng.normal(size=reference.config.modality_dims[0]).astype(np.float32),
           "observation.torque": rng.normal(size=reference.config.modality_dims[1]).astype(np.float32)}
    for key, (h, w) in (("agentview", (84, 84)), ("wrist", (32, 32))):
        obs[f"observation.images.{key}"] = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)

    def act(o):
        policy.reset()
        return policy.predict_action(o).actions

    a = act(obs)
    assert a.shape == (policy.horizon, 7) and np.isfinite(a).all()
    assert np.array_equal(act(obs), a)  # same observation, same noise: the same chunk
    flipped = dict(obs, **{"observation.images.wrist": obs["observation.images.wrist"][::-1].copy()})
    assert not np.allclose(act(flipped), a)  # the wrist frame moves the action
    assert not np.allclose(act(dict(obs, task="hold the signal")), a)  # so does the prompt
    with pytest.raises(KeyError, match="paligemma backbone needs 'observation.images.wrist'"):
        act({k: v for k, v in obs.items() if k != "observation.images.wrist"})

    # moss export of the trained run: the whole pi0, loadable whole, equal to the final checkpoint
    res = CliRunner().invoke(app, ["export", str(out), "--out", str(tmp_path / "export")])
    assert res.exit_code == 0, res.output
    again = load_whole(tmp_path / "export", tokenizer_model, ("tactile", "torque"))
    for k, v in again.state_dict().items():
        if k.startswith(("expert.", "backbone.")):
            assert torch.equal(v, final[k]), k


def test_windows_carry_the_frames_of_the_current_step_only(checkpoint, tokenizer_model, camera_dataset):
    from moss_core.data.lerobot import LeRobotDataset
    from moss_core.data.order import batch_indices
    from moss_core.recipe import distributed
    from moss_core.recipe.runner import make_batch, prepare
    from moss_core.recipe.schema import load_recipe

    _, folder = checkpoint
    args = train_args(camera_dataset, "unused", folder, tokenizer_model)
    prep = prepare(load_recipe("sim_pi0_small", args[7:]), camera_dataset)  # the overrides after -q
    assert sorted(prep.windows.images) == sorted(IMAGES)
    assert all(k in prep.dataset.mapped for k in IMAGES)  # camera frames memory-mapped, not loaded
    batch = make_batch(prep, 3, distributed.DistContext())
    idx = batch_indices(prep.recipe.seed, 3, len(prep.dataset), prep.recipe.batch_size)
    ds = LeRobotDataset(camera_dataset)
    for key, (h, w) in zip(IMAGES, ((84, 84), (32, 32))):
        assert batch[key].shape == (len(idx), 3, h, w)  # one frame per sample, not a chunk of H
        for row, t in enumerate(idx):
            expected = torch.from_numpy(np.array(ds.image(key, int(t)))).permute(2, 0, 1).float() / 255.0
            assert torch.equal(batch[key][row], expected)
    assert batch["task"] == [ds.task(int(t)) for t in idx]


def test_stage2_keeps_the_backbone_frozen_unless_the_recipe_says(checkpoint, tokenizer_model, camera_dataset,
                                                                 tmp_path):
    weights, folder = checkpoint
    out = tmp_path / "frozen"
    res = CliRunner().invoke(app, train_args(camera_dataset, out, folder, tokenizer_model, "stage1.steps=0",
                                             "stage2.steps=1", "stage2.freeze_backbone=true"))
    assert res.exit_code == 0, res.output
    final, _, _ = read_checkpoint(out)
    released = released_parts(weights, load_whole(folder, tokenizer_model, ("tactile", "torque")))
    assert all(torch.equal(final[k], v) for k, v in released.items() if k.startswith("backbone."))
    assert any(not torch.equal(final[k], v) for k, v in released.items() if k.startswith("expert."))


def test_training_without_a_tokenizer_is_refused_before_the_run_starts(checkpoint, camera_dataset, tmp_path):
    _, folder = checkpoint
    out = tmp_path / "none"
    res = CliRunner().invoke(app, ["train", "sim_pi0_small", "--data", str(camera_dataset), "--out", str(out), "-q",
                                   "backbone=paligemma", f"weights={folder}",
                                   f'backbone_kwargs={{vision = {{num_heads = {VISION["num_heads"]}}}}}'])
    assert res.exit_code == 2 and "paligemma backbone needs its tokenizer to train" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not out.exists()
