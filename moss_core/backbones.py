"""Backbones: where h_t (the visual-language features the expert attends to) comes from.

A backbone maps a batch (dict of tensors, already normalised) to tokens h_t [B, S, Dh] and
their mask [B, S].  Dh is the expert's ``cond_dim``.  Built-ins:

    lowdim : visible scene features (``observation.environment_state``), state, and a learned
             embedding of the task string (hashed words).  What the simulation suite uses.
    image  : a small conv encoder over rendered camera frames, plus state and task tokens.
    cached : frozen VLM features stored per frame in the dataset (GR00T N1.5 keeps its VLM
             frozen), so MoSS training never runs the VLM.

A real VLM plugs in through the same interface (``moss.backbones`` entry point).  A backbone
says what it reads, so the data path (recipe runner, ``MossPolicy``, ``example_batch``) needs no
edit for a new one:

    configure(features, embodiment, kwargs)  classmethod: its options completed from a dataset's
                                             features (e.g. ``env_dim`` from the feature shape)
    inputs()                                 the per-frame keys it reads beyond ``observation.state``
                                             and ``task``, each a :class:`BackboneInput`
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import torch
from torch import Tensor, nn


INPUT_KINDS = ("vector", "image", "raw")


@dataclass(frozen=True)
class BackboneInput:
    """One per-frame dataset key a backbone reads, and how the data path delivers it.

    kind:   "vector" float features at frame t, normalised (mean_std) -> [B, *shape]
            "image"  a camera frame, uint8 [h, w, 3] in the dataset -> [B, 3, h, w] float in [0, 1]
            "raw"    stored per frame and passed through as is (cached VLM features, masks)
    shape:  per-frame shape in the batch; -1 marks a token axis of any length (S)
    required: a dataset (or an observation) without it is an error; else it is used when present
    """

    key: str
    kind: str = "vector"
    shape: tuple[int, ...] = ()
    required: bool = True

    def __post_init__(self) -> None:
        if self.kind not in INPUT_KINDS:
            raise ValueError(f"backbone input '{self.key}': kind '{self.kind}' is not one of {', '.join(INPUT_KINDS)}")


def feature_size(features: Mapping[str, Mapping[str, Any]], key: str) -> int:
    """Number of values per frame of a dataset feature (``info.json`` "shape")."""
    return int(math.prod(features[key]["shape"]))


class Backbone(nn.Module):
    """Base class.  Subclasses set ``name`` and ``input_keys``, implement ``forward`` and, where
    they read more than state and task, ``inputs`` (and ``configure`` for options a dataset fixes)."""

    name: ClassVar[str] = ""
    #: every batch key the backbone may read (shown by `moss list backbones`)
    input_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, **kwargs: Any):
        """out_dim: Dh (the expert's cond_dim); state_dim: the embodiment's state width;
        embodiment: its EmbodimentSpec (cameras etc.), passed by the builder."""
        super().__init__()
        if kwargs:
            raise TypeError(f"{type(self).__name__} got unknown option(s) {sorted(kwargs)}")
        self.out_dim, self.state_dim = out_dim, state_dim

    @classmethod
    def configure(cls, features: Mapping[str, Mapping[str, Any]], embodiment, kwargs: Mapping[str, Any]) -> dict[str, Any]:
        """The backbone's options for a dataset with these ``features`` (its ``meta/info.json``
        "features"); options already in ``kwargs`` win.  Default: ``kwargs`` unchanged."""
        return dict(kwargs)

    def inputs(self) -> tuple[BackboneInput, ...]:
        """The per-frame keys this (configured) backbone reads besides ``observation.state`` and ``task``."""
        return ()

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        """batch -> (h_t [B, S, Dh], mask [B, S] bool)"""
        raise NotImplementedError


class TaskTokenizer:
    """Words -> hashed bucket ids (deterministic across processes, no vocabulary file)."""

    def __init__(self, buckets: int = 1024, max_len: int = 12):
        self.buckets, self.max_len = buckets, max_len

    def __call__(self, tasks: list[str], device=None) -> tuple[Tensor, Tensor]:
        """tasks -> ids [B, L] long, mask [B, L] bool (bucket 0 is padding)."""
        ids = torch.zeros(len(tasks), self.max_len, dtype=torch.long)
        for i, text in enumerate(tasks):
            words = re.findall(r"[a-z0-9]+", text.lower())[: self.max_len]
            for j, w in enumerate(words):
                ids[i, j] = 1 + zlib.crc32(w.encode()) % (self.buckets - 1)
        return ids.to(device), (ids != 0).to(device)


class _StateTaskTokens(nn.Module):
    """Shared by the built-in backbones: one state token and the task-word tokens."""

    def __init__(self, out_dim: int, state_dim: int, buckets: int = 1024, max_len: int = 12):
        super().__init__()
        self.tokenizer = TaskTokenizer(buckets, max_len)
        self.word = nn.Embedding(buckets, out_dim, padding_idx=0)
        self.state = nn.Linear(state_dim, out_dim)
        self.kind = nn.Parameter(torch.randn(3, out_dim) * 0.02)  # token types: state, task, scene

    def forward(self, batch: dict[str, Any], device) -> tuple[Tensor, Tensor]:
        state = batch["observation.state"]
        B = state.shape[0]
        tasks = batch.get("task")
        if tasks is None:
            tasks = [""] * B
        elif isinstance(tasks, str):
            tasks = [tasks] * B
        ids, mask = self.tokenizer(list(tasks), device)
        s = (self.state(state) + self.kind[0])[:, None]  # [B, 1, Dh]
        w = self.word(ids) + self.kind[1]  # [B, L, Dh]
        tokens = torch.cat([s, w], dim=1)
        valid = torch.cat([torch.ones(B, 1, dtype=torch.bool, device=device), mask], dim=1)
        return tokens, valid


class LowDimBackbone(Backbone):
    """Scene features + state + task -> h_t [B, 1 + L + n_scene, Dh]."""

    name = "lowdim"
    input_keys = ("observation.state", "observation.environment_state", "task")

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, env_dim: int = 0, scene_tokens: int = 4,
                 hidden: int = 128):
        super().__init__(out_dim, state_dim, embodiment)
        self.env_dim, self.scene_tokens = env_dim, scene_tokens
        self.common = _StateTaskTokens(out_dim, state_dim)
        if env_dim > 0:
            self.scene = nn.Sequential(nn.Linear(env_dim, hidden), nn.GELU(), nn.Linear(hidden, scene_tokens * out_dim))

    ENV_KEY: ClassVar[str] = "observation.environment_state"

    @classmethod
    def configure(cls, features, embodiment, kwargs):
        out = dict(kwargs)
        if cls.ENV_KEY in features:  # visible scene features, when the dataset has them
            out.setdefault("env_dim", feature_size(features, cls.ENV_KEY))
        return out

    def inputs(self) -> tuple[BackboneInput, ...]:
        return (BackboneInput(self.ENV_KEY, "vector", (self.env_dim,)),) if self.env_dim > 0 else ()

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        state = batch["observation.state"]
        tokens, valid = self.common(batch, state.device)
        if self.env_dim > 0:
            env = batch["observation.environment_state"]
            if env.shape[-1] != self.env_dim:
                raise ValueError(f"lowdim backbone built for env_dim {self.env_dim}, got {env.shape[-1]}")
            scene = self.scene(env).reshape(env.shape[0], self.scene_tokens, self.out_dim) + self.common.kind[2]
            tokens = torch.cat([tokens, scene], dim=1)
            valid = torch.cat([valid, torch.ones(env.shape[0], self.scene_tokens, dtype=torch.bool, device=env.device)], 1)
        return tokens, valid


class ImageBackbone(Backbone):
    """A small conv encoder per camera: frames [B, 3, h, w] -> a 4x4 grid of tokens each."""

    name = "image"
    input_keys = ("observation.state", "task")

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, cameras: tuple[str, ...] | None = None,
                 channels: int = 32):
        super().__init__(out_dim, state_dim, embodiment)
        if cameras is None:
            cameras = tuple(c.name for c in embodiment.cameras) if embodiment is not None else ("agentview",)
        self.cameras = tuple(cameras)
        self.common = _StateTaskTokens(out_dim, state_dim)
        self.conv = nn.Sequential(
            nn.Conv2d(3, channels, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool2d(4),
        )
        self.proj = nn.Linear(channels, out_dim)
        self.camera = nn.Parameter(torch.randn(len(self.cameras), 16, out_dim) * 0.02)
        sizes = {c.name: (c.height, c.width) for c in embodiment.cameras} if embodiment is not None else {}
        self.frame_sizes = {c: sizes.get(c, (64, 64)) for c in self.cameras}

    def inputs(self) -> tuple[BackboneInput, ...]:
        return tuple(BackboneInput(f"observation.images.{c}", "image", (3, *self.frame_sizes[c])) for c in self.cameras)

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        state = batch["observation.state"]
        tokens, valid = self.common(batch, state.device)
        for i, cam in enumerate(self.cameras):
            key = f"observation.images.{cam}"
            if key not in batch:
                raise KeyError(f"image backbone needs '{key}' in the batch (cameras: {', '.join(self.cameras)})")
            grid = self.conv(batch[key])  # [B, C, 4, 4]
            t = self.proj(grid.flatten(2).transpose(1, 2)) + self.camera[i]  # [B, 16, Dh]
            tokens = torch.cat([tokens, t], 1)
            valid = torch.cat([valid, torch.ones(t.shape[:2], dtype=torch.bool, device=t.device)], 1)
        return tokens, valid


class CachedBackbone(Backbone):
    """Frozen VLM features stored in the dataset: ``observation.vlm_features`` [B, S, Dv] and
    ``observation.vlm_mask`` [B, S].  A linear map is added only when Dv != Dh."""

    name = "cached"
    input_keys = ("observation.vlm_features", "observation.vlm_mask")

    def __init__(self, out_dim: int, state_dim: int, embodiment=None, feature_dim: int | None = None):
        super().__init__(out_dim, state_dim, embodiment)
        self.feature_dim = feature_dim or out_dim
        self.proj = nn.Identity() if self.feature_dim == out_dim else nn.Linear(self.feature_dim, out_dim)

    @classmethod
    def configure(cls, features, embodiment, kwargs):
        out = dict(kwargs)
        if "observation.vlm_features" in features:
            out.setdefault("feature_dim", int(features["observation.vlm_features"]["shape"][-1]))
        return out

    def inputs(self) -> tuple[BackboneInput, ...]:
        return (BackboneInput("observation.vlm_features", "raw", (-1, self.feature_dim)),
                BackboneInput("observation.vlm_mask", "raw", (-1,), required=False))

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor]:
        feats = batch["observation.vlm_features"]
        if feats.dtype == torch.float16:  # stored compactly by `moss features`; computed in fp32
            feats = feats.float()
        if feats.shape[-1] != self.feature_dim:
            raise ValueError(f"cached backbone expects features of width {self.feature_dim}, got {feats.shape[-1]}")
        mask = batch.get("observation.vlm_mask")
        if mask is None:
            mask = torch.ones(feats.shape[:2], dtype=torch.bool, device=feats.device)
        return self.proj(feats), mask.bool()
