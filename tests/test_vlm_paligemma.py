"""The ``paligemma`` backbone against transformers' PaliGemma, and pi0 whole (image + text +
state -> velocity) against transformers' prefix + the plain-torch pi0 reference.  Reduced
sizes, random weights, a SentencePiece model trained here."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file

# transformers itself is imported by the fixture that builds its PaliGemma: collecting this file in
# every pytest worker would otherwise import it (~1 s) in workers that never run these tests
if importlib.util.find_spec("transformers") is None:
    pytest.skip("the [vlm] extra (transformers) is part of [test]", allow_module_level=True)
spm = pytest.importorskip("sentencepiece", reason="the [vlm] extra (sentencepiece) is part of [test]")

from moss_core.io import CheckpointError
from moss_core.vlm import conversion
from moss_core.vlm.images import pi0_pixels, resize_with_pad
from moss_core.vlm.paligemma import PaliGemmaBackbone
from moss_core.vlm.tokenizer import PromptTokenizer
from tests.reference import pi0_reference as ref

DIMS = {
    "prefix": dict(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
    "expert": dict(width=24, depth=2, mlp_dim=48, num_heads=2, num_kv_heads=1, head_dim=8),
    "state_dim": 12,
    "action_dim": 8,
    "horizon": 4,
}
LEROBOT_CONFIG = {"type": "pi0", "chunk_size": 4, "n_action_steps": 4, "max_state_dim": 12, "max_action_dim": 8,
                  "num_inference_steps": 10}
VISION = dict(width=16, depth=2, mlp_dim=40, num_heads=2, patch_size=8, image_size=32)  # P = 16 tokens
CAMERAS = ("agentview", "wrist")
MAX_TOKENS = 20
PROMPTS = ["pick up the red cube", "place_the cube\nin the bin", "wipe the board", "sort the heavy block"]


@pytest.fixture(scope="module")
def tokenizer_model(tmp_path_factory):
    """A tiny SentencePiece model with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3)."""
    folder = tmp_path_factory.mktemp("spm")
    text = [p.replace("_", " ").replace("\n", " ") for p in PROMPTS] * 20 + [
        "move the arm to the left", "open and close the gripper", "push the object slowly", "lift it up high"] * 20
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(text), model_prefix=str(folder / "tok"), vocab_size=48, model_type="unigram",
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, user_defined_symbols=["\n"], hard_vocab_limit=False,
        minloglevel=2, remove_extra_whitespaces=False,
    )
    return folder / "tok.model"


@pytest.fixture(scope="module")
def paligemma(tokenizer_model):
    """transformers' PaliGemma at reduced size, every parameter random (norms included)."""
    import transformers

    vocab = PromptTokenizer(tokenizer_model).vocab_size
    p = DIMS["prefix"]
    config = transformers.PaliGemmaConfig(
        vision_config=dict(model_type="siglip_vision_model", hidden_size=VISION["width"],
                           intermediate_size=VISION["mlp_dim"], num_hidden_layers=VISION["depth"],
                           num_attention_heads=VISION["num_heads"], patch_size=VISION["patch_size"],
                           image_size=VISION["image_size"], vision_use_head=False),
        text_config=dict(model_type="gemma", hidden_size=p["width"], intermediate_size=p["mlp_dim"],
                         num_hidden_layers=p["depth"], num_attention_heads=p["num_heads"],
                         num_key_value_heads=p["num_kv_heads"], head_dim=p["head_dim"], vocab_size=vocab),
        projection_dim=p["width"], image_token_index=vocab,
    )
    torch.manual_seed(0)
    model = transformers.PaliGemmaForConditionalGeneration(config).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for param in model.parameters():
            scale = 0.2 if param.dim() == 1 else 1.0 / math.sqrt(param.shape[-1])
            param.copy_(torch.randn(param.shape, generator=g) * scale)
    return model


def lerobot_weights(paligemma, layout="model_language_model"):
    """A pi0 checkpoint: the reference's LM / expert / projections + PaliGemma's vision half."""
    w = {k: v for k, v in ref.random_weights(DIMS, layout, seed=0).items()
         if not any(part in k for part in ("vision_tower", "multi_modal_projector", "embed_tokens"))}
    for key, value in paligemma.state_dict().items():
        for ours in ("vision_tower.", "multi_modal_projector.", "embed_tokens."):
            if ours in key:
                name = key[key.index(ours):]
                w[conversion.checkpoint_key(name, layout)] = value.detach().clone().contiguous()
    return w


def write_checkpoint(weights, folder):
    folder.mkdir(parents=True, exist_ok=True)
    save_file(weights, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps(LEROBOT_CONFIG))
    return folder


@pytest.fixture(scope="module")
def checkpoint(paligemma, tmp_path_factory):
    weights = lerobot_weights(paligemma)
    return weights, write_checkpoint(weights, tmp_path_factory.mktemp("pi0"))


def frames(B=2, seed=3):
    g = torch.Generator().manual_seed(seed)
    return {"observation.images.agentview": torch.rand(B, 3, 84, 84, generator=g),  # square, downscaled
            "observation.images.wrist": torch.rand(B, 3, 24, 40, generator=g)}  # wide: padded top and bottom


def backbone_of(tokenizer_model, checkpoint_folder, **kw):
    return PaliGemmaBackbone(DIMS["prefix"]["width"], 9, tokenizer=tokenizer_model, weights=checkpoint_folder,
                             vision={"num_heads": VISION["num_heads"]}, cameras=CAMERAS, max_tokens=MAX_TOKENS, **kw)


def transformers_prefix(paligemma, batch, ids):
    """PaliGemma's own ``inputs_embeds`` (what it hands its language model) for pi0's token order:
    [image tokens camera 0, camera 1, prompt ids]."""
    B = ids.shape[0]
    P = (VISION["image_size"] // VISION["patch_size"]) ** 2
    image_ids = torch.full((B, len(CAMERAS) * P), paligemma.config.image_token_id, dtype=torch.long)
    pixels = torch.stack([pi0_pixels(batch[f"observation.images.{c}"], VISION["image_size"]) for c in CAMERAS], 1)
    seen = {}
    hook = paligemma.model.language_model.register_forward_pre_hook(
        lambda mod, args, kwargs: seen.update(embeds=kwargs["inputs_embeds"]), with_kwargs=True)
    try:
        with torch.no_grad():
            paligemma(input_ids=torch.cat([image_ids, ids], 1), pixel_values=pixels.flatten(0, 1))
    finally:
        hook.remove()
    return seen["embeds"]


def test_prefix_embeddings_equal_transformers_paligemma(paligemma, checkpoint, tokenizer_model):
    _, folder = checkpoint
    backbone = backbone_of(tokenizer_model, folder)
    assert backbone.weights_report.loaded == sum(1 for _ in backbone.parameters())
    batch = {**frames(), "task": PROMPTS[:2]}
    h, mask = backbone(batch)
    ids, text_mask = backbone.tokenize(PROMPTS[:2])
    theirs = transformers_prefix(paligemma, batch, ids)
    P = backbone.tokens_per_camera
    assert h.shape == (2, len(CAMERAS) * P + MAX_TOKENS, DIMS["prefix"]["width"]) == theirs.shape
    torch.testing.assert_close(h, theirs, atol=1e-5, rtol=1e-5)
    assert mask[:, : len(CAMERAS) * P].all() and torch.equal(mask[:, len(CAMERAS) * P:], text_mask)
    assert not text_mask.all()  # the prompts are shorter than MAX_TOKENS: padding is masked
    # language tokens carry Gemma's sqrt(width) scale, image tokens do not
    raw = backbone.embed_tokens(ids)
    torch.testing.assert_close(h[:, len(CAMERAS) * P:], raw * math.sqrt(DIMS["prefix"]["width"]))
    # each camera's frame moves only its own tokens
    other = dict(batch, **{"observation.images.wrist": batch["observation.images.wrist"].flip(-1)})
    h2, _ = backbone(other)
    torch.testing.assert_close(h2[:, :P], h[:, :P], atol=0, rtol=0)
    assert not torch.allclose(h2[:, P: 2 * P], h[:, P: 2 * P])


def test_pi0_whole_image_text_state_to_velocity_equals_reference(paligemma, checkpoint, tokenizer_model):
    """registry + builder + MossModel: frames + prompt + state -> pi0 velocity, against
    transformers' PaliGemma prefix fed to the plain-torch pi0 reference."""
    from moss_core.builder import build_policy
    from moss_core.registry import REGISTRY

    weights, folder = checkpoint
    assert REGISTRY.get("backbones", "paligemma") is PaliGemmaBackbone
    model = build_policy("robosuite_panda", (), "pi0", "small", "paligemma", "base", weights=folder,
                         backbone_kwargs={"tokenizer": str(tokenizer_model), "weights": str(folder),
                                          "vision": {"num_heads": 2}, "cameras": list(CAMERAS),
                                          "max_tokens": MAX_TOKENS}).eval()
    g = torch.Generator().manual_seed(5)
    state = torch.randn(2, 10, generator=g)  # robosuite_panda state; pi0 pads it to 12
    batch = {**frames(seed=4), "task": PROMPTS[2:], "observation.state": state}
    x_t = torch.randn(2, DIMS["horizon"], DIMS["action_dim"], generator=g)
    t = torch.tensor([0.25, 0.9])
    with torch.no_grad():
        ours = model.expert.velocity(model.observation(batch), x_t, t)
    ids, text_mask = model.backbone.tokenize(PROMPTS[2:])
    prefix = transformers_prefix(paligemma, batch, ids)
    prefix_mask = torch.cat([torch.ones(2, prefix.shape[1] - MAX_TOKENS, dtype=torch.bool), text_mask], 1)
    padded_state = torch.nn.functional.pad(state, (0, DIMS["state_dim"] - 10))
    theirs = ref.velocity(weights, DIMS, "model_language_model", prefix, prefix_mask, padded_state, x_t, t)
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # the prompt matters: another task string moves the velocity
    with torch.no_grad():
        other = model.expert.velocity(model.observation({**batch, "task": PROMPTS[:2]}), x_t, t)
    assert not torch.allclose(other, ours, atol=1e-4)
    # the checkpoint loads whole: what the expert leaves is exactly the backbone's, but pi0's unused LM heads
    skipped = {k for group, keys in model.weights_report.unused.items() if group != "lm_head" for k in keys}
    assert skipped == set(conversion.backbone_tensors(model.backbone)) and model.backbone.weights_report.loaded == len(skipped)
    assert set(model.weights_report.unused) <= {"vision_tower", "multi_modal_projector", "embed_tokens", "lm_head"}
    # frozen by default: the backbone takes no gradient
    assert not any(p.requires_grad for p in model.backbone.parameters()) and not model.backbone.training


def test_old_layout_and_unprefixed_keys_load_the_same(paligemma, checkpoint, tokenizer_model, tmp_path):
    weights, folder = checkpoint
    old = lerobot_weights(paligemma, "language_model_model")
    old = {k.replace(ref.LM["model_language_model"], ref.LM["language_model_model"]): v for k, v in old.items()}
    bare = {k[len("model."):] if k.startswith("model.paligemma_with_expert.") else k: v for k, v in weights.items()}
    reference = backbone_of(tokenizer_model, folder).state_dict()
    for name, w in (("old", old), ("bare", bare)):
        other = backbone_of(tokenizer_model, write_checkpoint(w, tmp_path / name))
        assert other.weights_report.layout == ("language_model_model" if name == "old" else "model_language_model")
        assert reference.keys() == other.state_dict().keys()
        assert all(torch.equal(reference[k], v) for k, v in other.state_dict().items())


def test_sizes_are_read_from_the_checkpoint(checkpoint, tokenizer_model):
    _, folder = checkpoint
    backbone = backbone_of(tokenizer_model, folder)
    assert backbone.vision_size.width == VISION["width"] and backbone.vision_size.depth == VISION["depth"]
    assert backbone.vision_size.image_size == VISION["image_size"] and backbone.tokens_per_camera == 16
    assert PaliGemmaBackbone.output_width(weights=folder) == DIMS["prefix"]["width"]
    with pytest.raises(CheckpointError, match=r"width 16 does not say its head count.*candidates: 1, 2"):
        PaliGemmaBackbone(32, 9, weights=folder, cameras=CAMERAS)
    with pytest.raises(ValueError, match="embeds tokens at width 32, the expert needs out_dim 48"):
        PaliGemmaBackbone(48, 9, weights=folder, vision={"num_heads": 2}, cameras=CAMERAS)


def test_bad_checkpoints_name_the_tensor(checkpoint, tokenizer_model, tmp_path):
    weights, _ = checkpoint
    key = "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.1.mlp.fc2.weight"
    broken = {k: v for k, v in weights.items() if k != key}
    with pytest.raises(CheckpointError, match=r"missing 1 backbone tensor\(s\): .*layers\.1\.mlp\.fc2\.weight"):
        backbone_of(tokenizer_model, write_checkpoint(broken, tmp_path / "m"))
    proj = "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.bias"
    bad = dict(weights, **{proj: torch.zeros(7)})
    with pytest.raises(CheckpointError, match=r"linear\.bias has shape \[7\], the backbone needs \[32\]"):
        backbone_of(tokenizer_model, write_checkpoint(bad, tmp_path / "s"))
    gr00t_like = {"action_head.model.transformer_blocks.0.attn1.to_q.weight": torch.zeros(4, 4)}
    with pytest.raises(CheckpointError, match="no SigLIP vision tower layout"):
        backbone_of(tokenizer_model, write_checkpoint(gr00t_like, tmp_path / "g"))


def test_tokenizer_is_openpi_prompt_format(tokenizer_model):
    tok = PromptTokenizer(tokenizer_model, max_len=MAX_TOKENS)
    sp = spm.SentencePieceProcessor(model_file=str(tokenizer_model))
    ids, mask = tok(["  place_the cube\nin the bin ", "x " * 40])
    expected = [sp.bos_id()] + sp.encode("place the cube in the bin") + sp.encode("\n")
    assert ids[0, : len(expected)].tolist() == expected and mask[0].sum() == len(expected) < MAX_TOKENS
    assert ids[0, len(expected):].eq(0).all() and not mask[0, len(expected):].any()
    assert mask[1].all() and ids[1, 0] == sp.bos_id()  # cut at max_len
    with pytest.raises(FileNotFoundError, match="tokenizer model .*nope.model does not exist"):
        PromptTokenizer(tokenizer_model.parent / "nope.model")


def test_resize_with_pad_keeps_aspect_and_centres():
    img = torch.rand(1, 3, 20, 40)
    out = resize_with_pad(img, 32, 32)
    assert out.shape == (1, 3, 32, 32)
    band = out[0, :, 8:24]  # 20 x 40 -> 16 x 32, 8 black rows above and below
    assert out[0, :, :8].eq(0).all() and out[0, :, 24:].eq(0).all() and band.gt(0).float().mean() > 0.9
    torch.testing.assert_close(band.mean(), img.mean(), atol=0.02, rtol=0)
    odd = resize_with_pad(torch.rand(1, 3, 30, 32), 32, 32)  # 2 rows of padding: 1 top, 1 bottom
    assert odd[0, :, 0].eq(0).all() and odd[0, :, -1].eq(0).all() and odd[0, :, 1].gt(0).any()
    same = torch.rand(2, 3, 32, 32)
    torch.testing.assert_close(pi0_pixels(same, 32), same * 2 - 1, atol=0, rtol=0)
    px = pi0_pixels(torch.rand(2, 3, 50, 70), 224)
    assert px.shape == (2, 3, 224, 224) and px.min() >= -1 and px.max() <= 1
    with pytest.raises(ValueError, match=r"images must be \[B, 3, h, w\]"):
        pi0_pixels(torch.rand(2, 32, 32, 3))


@pytest.mark.slow  # a python process
def test_entry_point_imports_without_transformers():
    """`moss list backbones` in a core install: the entry point resolves with transformers absent,
    and building one names the extra."""
    code = (
        "import sys; sys.modules['transformers'] = None; sys.modules['sentencepiece'] = None\n"
        "from moss_core.registry import REGISTRY\n"
        "cls = REGISTRY.get('backbones', 'paligemma')\n"
        "assert not REGISTRY.failures('backbones'), REGISTRY.failures('backbones')\n"
        "try:\n    cls(32, 9)\nexcept ImportError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "pip install 'moss[vlm]'" in out and "transformers" in out


def test_moss_features_stores_the_paligemma_prefix(checkpoint, tokenizer_model, tmp_path):
    """`moss features --backbone paligemma`: the stored fp16 h_t is the backbone's prefix, frame by frame."""
    import numpy as np
    from typer.testing import CliRunner

    from moss_core.cli.app import app
    from moss_core.data.lerobot import LeRobotDataset, LeRobotWriter
    from moss_core.features import FEATURES_KEY, MASK_KEY

    _, folder = checkpoint
    feats = {"observation.images.agentview": {"dtype": "image", "shape": [40, 40, 3]},
             "observation.images.wrist": {"dtype": "image", "shape": [24, 40, 3]},
             "observation.state": {"dtype": "float32", "shape": [10]}, "action": {"dtype": "float32", "shape": [7]}}
    rng = np.random.default_rng(0)
    root = tmp_path / "data"
    with LeRobotWriter.create(root, 20, "robosuite_panda", feats) as w:
        for e in range(2):
            for _ in range(3):
                w.add_frame({k: (rng.integers(0, 256, ft["shape"], dtype=np.uint8) if ft["dtype"] == "image"
                                 else rng.normal(size=ft["shape"]).astype(np.float32)) for k, ft in feats.items()},
                            PROMPTS[e])
            w.save_episode()
    options = ["--set", f"tokenizer={tokenizer_model}", "--set", f"weights={folder}", "--set", 'vision={"num_heads": 2}',
               "--set", f"cameras={json.dumps(list(CAMERAS))}", "--set", f"max_tokens={MAX_TOKENS}"]
    result = CliRunner().invoke(app, ["features", "-b", "paligemma", "-d", str(root), "--batch-size", "4", "-q", *options])
    assert result.exit_code == 0, result.output
    ds = LeRobotDataset(root)
    S = len(CAMERAS) * 16 + MAX_TOKENS
    assert ds.arrays[FEATURES_KEY].shape == (6, S, DIMS["prefix"]["width"]) and ds.arrays[FEATURES_KEY].dtype == np.float16
    backbone = backbone_of(tokenizer_model, folder)
    for i in (0, 4):
        batch = {f"observation.images.{c}": torch.from_numpy(np.array(ds.image(f"observation.images.{c}", i))).permute(2, 0, 1)[None]
                 .float() / 255.0 for c in CAMERAS}
        h, mask = backbone({**batch, "task": [ds.task(i)]})
        np.testing.assert_allclose(ds.arrays[FEATURES_KEY][i].astype(np.float32), h[0].numpy(), rtol=1e-3, atol=1e-2)
        assert np.array_equal(ds.arrays[MASK_KEY][i], mask[0].numpy())
