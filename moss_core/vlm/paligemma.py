"""The ``paligemma`` backbone: pi0's prefix tokens h_t from camera frames and the task string.

Axis alphabet: B batch, C cameras, P image tokens per camera ((image_size / patch)^2, 256 at
224 px with 14 px patches), L language tokens (max_len, pi0: 48), V SigLIP width, Dh the
language model's width (= the backbone's out_dim = pi0's cond_dim), S = C * P + L.

    image tokens    multi_modal_projector(SigLIP(pi0_pixels(frame)))      [B, P, Dh] per camera
    language tokens embed_tokens(ids) * sqrt(Dh)                          [B, L, Dh]
    h_t             [camera 0 tokens, ..., camera C-1 tokens, language]   [B, S, Dh]
    mask            True for image tokens and the prompt's ids, False for padding ids

Exactly what PaliGemma hands its language model as ``inputs_embeds`` (and what pi0's
``embed_prefix`` builds): the Gemma embedding scale sqrt(Dh) is applied to language tokens
only; image tokens enter unscaled.  The language model itself is pi0's prefix member
(``moss_core.experts.pi0.PI0Prefix``), not part of the backbone.

The SigLIP tower is ``transformers``' own ``SiglipVisionModel``; the module imports without
``transformers`` (the registry lists the backbone in a core install), building one needs the
``[vlm]`` extra.

Training.  The backbone declares its cameras as image inputs (``inputs()``), so ``moss train``
with ``backbone = "paligemma"`` feeds it each window's camera frames at the current step t
(``observation.images.<cam>``, [B, 3, h, w] in [0, 1]) and the task strings, and
``MossPolicy.predict_action`` does the same with an observation's frames (uint8 [h, w, 3]).
Whether it trains is the stage's ``freeze_backbone`` (the recipe runner sets
``requires_grad``): frozen in stage 1 always (bit-identical, like the expert), and in stage 2
frozen unless ``stage2.freeze_backbone = false`` (the paper fine-tunes the whole VLA; LeRobot
keeps ``freeze_vision_encoder``).  The backbone runs with gradients exactly when one of its
parameters requires them.  Outside the runner ``trainable`` sets that initial state (default
False: frozen).  SigLIP has no dropout, so train / eval mode does not change h_t.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from moss_core.backbones import Backbone, BackboneInput
from moss_core.vlm import conversion
from moss_core.vlm.images import pi0_pixels
from moss_core.vlm.requirements import require
from moss_core.vlm.sizes import SIGLIP_SIZES, SiglipSize
from moss_core.vlm.tokenizer import PI0_MAX_TOKENS, PromptTokenizer

IMAGE_PREFIX = "observation.images."
#: PaliGemma's vocabulary (Gemma's 256k SentencePiece pieces + 1024 location + 128 segmentation tokens)
PALIGEMMA_VOCAB = 257_152


def siglip_config(size: SiglipSize):
    """The ``transformers.SiglipVisionConfig`` of ``size`` (no pooling head: PaliGemma uses all tokens)."""
    transformers = require("transformers", "the paligemma backbone's SigLIP tower")
    return transformers.SiglipVisionConfig(
        hidden_size=size.width, intermediate_size=size.mlp_dim, num_hidden_layers=size.depth,
        num_attention_heads=size.num_heads, num_channels=3, image_size=size.image_size,
        patch_size=size.patch_size, layer_norm_eps=size.layer_norm_eps, hidden_act="gelu_pytorch_tanh",
        attention_dropout=0.0, vision_use_head=False,
    )


class PaliGemmaBackbone(Backbone):
    """Camera frames + task string -> h_t [B, C * P + L, Dh], mask [B, C * P + L].

    out_dim      Dh, the language model width (pi0 full: 2048); the projector's output and the
                 embedding table's width.
    tokenizer    path to PaliGemma's SentencePiece ``tokenizer.model`` (needed to run, not to build).
    weights      a LeRobot pi0 checkpoint (file, shard index or folder): the vision tower,
                 projector and token embedding are read from it and the tower's size with them
                 (``size`` / ``vision`` are then only the fallback for what shapes cannot tell).
    size         "full" (SigLIP So400m/14 at 224 px) or "small"; ``vision`` overrides fields of
                 ``SiglipSize`` (width, depth, mlp_dim, num_heads, patch_size, image_size).
    vocab_size   embedding rows (default PaliGemma's 257152, or the checkpoint's).
    max_tokens   L (pi0: 48).  cameras: names (``observation.images.<name>``), default the
                 embodiment's (in ``moss train``: the dataset's, see ``configure``).
    trainable    the initial ``requires_grad`` (False: frozen); in ``moss train`` the stage's
                 ``freeze_backbone`` decides.
    """

    name = "paligemma"
    input_keys = ("task",)
    #: with ``build_policy(weights=...)`` and no backbone ``weights`` option, the backbone's tensors
    #: are read from the same (whole pi0) checkpoint as the expert's
    reads_expert_checkpoint: bool = True

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, tokenizer: str | os.PathLike | None = None,
                 weights: str | os.PathLike | None = None, size: str = "full", vision: dict[str, Any] | None = None,
                 vocab_size: int | None = None, max_tokens: int = PI0_MAX_TOKENS,
                 cameras: tuple[str, ...] | list[str] | None = None, trainable: bool = False):
        super().__init__(out_dim, state_dim, embodiment)
        if size not in SIGLIP_SIZES:
            raise ValueError(f"paligemma backbone size '{size}' is not one of {', '.join(SIGLIP_SIZES)}")
        fields = {f.name for f in dataclasses.fields(SiglipSize)}
        unknown = sorted(set(vision or {}) - fields)
        if unknown:
            raise ValueError(f"paligemma vision option(s) {unknown} unknown; allowed: {', '.join(sorted(fields))}")
        checkpoint = conversion.open_checkpoint(weights) if weights is not None else None
        if checkpoint is not None:
            vision_size, ckpt_vocab, width = conversion.infer_sizes(checkpoint, SIGLIP_SIZES[size], vision or {})
            if width != out_dim:
                raise ValueError(f"paligemma checkpoint {weights} embeds tokens at width {width}, the expert needs "
                                 f"out_dim {out_dim} (its cond_dim)")
            if vocab_size is not None and vocab_size != ckpt_vocab:
                raise ValueError(f"paligemma vocab_size {vocab_size} disagrees with checkpoint {weights} ({ckpt_vocab})")
            vocab_size = ckpt_vocab
        else:
            vision_size = dataclasses.replace(SIGLIP_SIZES[size], **(vision or {}))
        if cameras is None:
            cameras = tuple(c.name for c in embodiment.cameras) if embodiment is not None else ("agentview",)
        if not cameras:
            raise ValueError("paligemma backbone needs at least one camera")
        transformers = require("transformers", "the paligemma backbone")
        self.vision_size = vision_size
        self.cameras = tuple(cameras)
        self.max_tokens = max_tokens
        self.trainable = trainable
        self.vision_tower = transformers.SiglipVisionModel(siglip_config(vision_size))
        self.multi_modal_projector = nn.Module()
        self.multi_modal_projector.linear = nn.Linear(vision_size.width, out_dim)
        self.embed_tokens = nn.Embedding(vocab_size or PALIGEMMA_VOCAB, out_dim)
        sizes = {c.name: (c.height, c.width) for c in embodiment.cameras} if embodiment is not None else {}
        side = vision_size.image_size
        self.frame_sizes = {c: sizes.get(c, (side, side)) for c in self.cameras}  # any size is resized with padding
        self.tokenizer_path = None if tokenizer is None else Path(tokenizer)
        self._tokenizer: PromptTokenizer | None = None
        if tokenizer is not None:
            self._tokenizer = PromptTokenizer(tokenizer, max_tokens)
            if self._tokenizer.vocab_size > self.embed_tokens.num_embeddings:
                raise ValueError(f"tokenizer {tokenizer} has {self._tokenizer.vocab_size} pieces, more than the "
                                 f"{self.embed_tokens.num_embeddings} embedding rows")
        if checkpoint is not None:
            self.weights_report = conversion.load_into(self, checkpoint)
        if not trainable:
            self.requires_grad_(False)

    @classmethod
    def configure(cls, features, embodiment, kwargs):
        """Cameras, when not given: every ``observation.images.*`` the dataset stores (as LeRobot's
        pi0 takes all its image features), the embodiment's cameras first in the embodiment's
        order, then the others in the dataset's.  Training needs the prompt tokenizer: without a
        ``tokenizer`` option this refuses before anything is written."""
        out = dict(kwargs)
        if out.get("tokenizer") is None:
            raise ValueError('paligemma backbone needs its tokenizer to train: set backbone_kwargs={"tokenizer": '
                             '"PATH/tokenizer.model"} (PaliGemma\'s SentencePiece model)')
        stored = [k[len(IMAGE_PREFIX):] for k, ft in features.items()
                  if k.startswith(IMAGE_PREFIX) and ft.get("dtype") in ("image", "video")]
        if "cameras" not in out and stored:
            own = [c.name for c in embodiment.cameras if c.name in stored] if embodiment is not None else []
            out["cameras"] = own + [c for c in stored if c not in own]
        return out

    def inputs(self) -> tuple[BackboneInput, ...]:
        """One image input per camera (frame t, [B, 3, h, w] in [0, 1]); the task string is always fed."""
        return tuple(BackboneInput(IMAGE_PREFIX + c, "image", (3, *self.frame_sizes[c])) for c in self.cameras)

    @classmethod
    def export_released(cls, tensors: dict[str, Tensor], layout: dict[str, str]) -> dict[str, Tensor]:
        """The backbone's tensors ({parameter name: tensor}) under LeRobot pi0 keys, in the PaliGemma
        layout of the expert's export (``layout["layout"]``, default transformers >= 4.52's), for
        ``moss export`` to write into the same checkpoint files as the expert (pi0 whole)."""
        return conversion.released_tensors(tensors, layout.get("layout", conversion.DEFAULT_LAYOUT))

    @classmethod
    def settled_options(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
        """With ``weights``: the options plus what the checkpoint's shapes fix (``vision`` in full,
        ``vocab_size``), so the model config alone rebuilds the backbone's shapes (``rebuild_options``)."""
        if kwargs.get("weights") is None:
            return kwargs
        size = kwargs.get("size", "full")
        if size not in SIGLIP_SIZES:
            raise ValueError(f"paligemma backbone size '{size}' is not one of {', '.join(SIGLIP_SIZES)}")
        vision, vocab, _ = conversion.infer_sizes(conversion.open_checkpoint(kwargs["weights"]), SIGLIP_SIZES[size],
                                                  dict(kwargs.get("vision") or {}))
        return {**kwargs, "vision": dataclasses.asdict(vision), "vocab_size": vocab}

    @classmethod
    def rebuild_options(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
        """Options to rebuild a saved backbone that then receives its own tensors: ``weights`` dropped
        when the config records the sizes it fixed (a run from before they were recorded keeps it)."""
        fields = {f.name for f in dataclasses.fields(SiglipSize)}
        if "vocab_size" in kwargs and fields <= set(kwargs.get("vision") or {}):
            return {k: v for k, v in kwargs.items() if k != "weights"}
        return dict(kwargs)

    @classmethod
    def output_width(cls, weights: str | os.PathLike | None = None, **_: Any) -> int | None:
        """Dh a checkpoint's embedding table fixes (None without ``weights``)."""
        if weights is None:
            return None
        return conversion.embedding_width(conversion.open_checkpoint(weights))

    @property
    def tokens_per_camera(self) -> int:
        return self.vision_size.tokens

    @property
    def embed_scale(self) -> float:
        """Gemma's embedding scale sqrt(Dh), applied to language tokens only."""
        return math.sqrt(self.out_dim)

    def train(self, mode: bool = True) -> PaliGemmaBackbone:
        # a frozen VLM stays in eval mode (SigLIP has no dropout: h_t is the same in either mode)
        return super().train(mode and self.trainable)

    @property
    def trains(self) -> bool:
        """True when any parameter requires a gradient (the runner's stage ``freeze_backbone`` decides)."""
        return any(p.requires_grad for p in self.parameters())

    def embed_images(self, images: Tensor) -> Tensor:
        """Camera frames [B, 3, h, w] in [0, 1] -> image tokens [B, P, Dh] (unscaled)."""
        pixels = pi0_pixels(images.to(self.multi_modal_projector.linear.weight.dtype), self.vision_size.image_size)
        hidden = self.vision_tower(pixel_values=pixels).last_hidden_state  # [B, P, V]
        return self.multi_modal_projector.linear(hidden)

    def embed_language(self, ids: Tensor) -> Tensor:
        """Token ids [B, L] -> language tokens embed(ids) * sqrt(Dh) [B, L, Dh]."""
        emb = self.embed_tokens(ids)
        return emb * torch.tensor(self.embed_scale, dtype=emb.dtype, device=emb.device)

    def tokenize(self, tasks: list[str], device=None) -> tuple[Tensor, Tensor]:
        """Task strings -> ids [B, L], mask [B, L]."""
        if self._tokenizer is None:
            raise ValueError("paligemma backbone has no tokenizer: pass backbone option tokenizer=PATH "
                             "(PaliGemma's SentencePiece tokenizer.model)")
        return self._tokenizer(tasks, device)

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.trains):
            return self._prefix(batch)

    def _prefix(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        keys = [f"observation.images.{cam}" for cam in self.cameras]
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(f"paligemma backbone needs '{missing[0]}' in the batch (cameras: {', '.join(self.cameras)})")
        B = batch[keys[0]].shape[0]
        device = batch[keys[0]].device
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("paligemma backbone needs 'task' (the prompt string) in the batch")
        tasks = [tasks] * B if isinstance(tasks, str) else list(tasks)
        if len(tasks) != B:
            raise ValueError(f"paligemma backbone got {len(tasks)} task strings for a batch of {B}")
        tokens = [self.embed_images(batch[k]) for k in keys]  # C x [B, P, Dh]
        ids, text_mask = self.tokenize(tasks, device)
        tokens.append(self.embed_language(ids))  # [B, L, Dh]
        image_mask = torch.ones(B, len(keys) * self.tokens_per_camera, dtype=torch.bool, device=device)
        return torch.cat(tokens, dim=1), torch.cat([image_mask, text_mask], dim=1)
