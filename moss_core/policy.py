"""MossPolicy: a trained checkpoint as a closed-loop controller (what `moss eval` drives).

    policy = MossPolicy.from_checkpoint("runs/sort")        # run dir or checkpoint dir
    policy.reset()                                          # new episode
    out = policy.predict_action({"observation.state": s, "observation.torque": tau_t, ...,
                                 "observation.environment_state": env, "task": "sort"}, dead=())
    out.actions [H, A] (un-normalised), out.futures {m: [H, d]}, out.attention, out.members

The policy keeps the last H frames of every modality itself: at the first step of an episode
the past window m_{t-H+1:t} is the current frame repeated and flagged as padding, exactly as
the training windows pad at an episode's start (moss_core.data.windows).  Normalisation uses
the statistics saved with the checkpoint (config.json "processor").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import torch

from moss_core.data.normalize import Normalizer
from moss_core.recipe import checkpoint as ckpt


@dataclass
class PolicyOutput:
    actions: np.ndarray  # [H, A] float32, un-normalised
    futures: dict[str, np.ndarray] = field(default_factory=dict)  # {m: [H, d]} un-normalised
    attention: np.ndarray | None = None  # [L, N, M, M] attention mass between members
    members: list[str] = field(default_factory=list)


class MossPolicy:
    def __init__(self, model: torch.nn.Module, normalizer: Normalizer, device: str | torch.device = "cpu",
                 num_steps: int | None = None, seed: int = 0, capture: bool = False, source: Path | None = None):
        self.model = model.to(device).eval()
        self.normalizer = normalizer
        self.device = torch.device(device)
        self.num_steps = num_steps
        self.capture = capture
        self.seed = seed
        self.source = source
        self.horizon = int(model.config.horizon)
        self.modalities = list(model.config.modalities)
        self._generator = torch.Generator(device=self.device)
        self.reset()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", fused_streams: bool | None = None,
                        **kwargs: Any) -> "MossPolicy":
        """``path``: a run dir (uses final/, else the latest step checkpoint) or a checkpoint dir.
        ``fused_streams``: run the streams fused or per stream (None: as the checkpoint was
        trained; the weights are the same either way)."""
        from moss_core.builder import build_from_config
        from moss_core.model import MossConfig

        state, config, ck = ckpt.read_checkpoint(path)
        if "processor" not in config:
            raise ckpt.CheckpointError(f"{ck}/config.json has no 'processor' (normalisation stats); not a moss train checkpoint")
        model = build_from_config(MossConfig.from_dict(config["model"]))
        if fused_streams is not None:
            model.use_fused_streams(fused_streams)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ckpt.CheckpointError(f"{ck}: weights do not match config: missing {sorted(missing)[:4]}, "
                                       f"unexpected {sorted(unexpected)[:4]}")
        seed = int(config.get("recipe", {}).get("seed", 0))
        return cls(model, Normalizer.from_dict(config["processor"]), device=device, seed=seed, source=ck, **kwargs)

    def reset(self) -> None:
        """Start of an episode: forget the past windows, restart the sampling noise."""
        self._past: dict[str, deque[np.ndarray]] = {m: deque(maxlen=self.horizon) for m in self.modalities}
        self._generator.manual_seed(self.seed)

    # -- one control step ----------------------------------------------------------------------
    def _window(self, m: str, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Push m_t; -> (past [H, d] = m_{t-H+1..t}, past_is_pad [H])."""
        buf = self._past[m]
        buf.append(frame)
        n = len(buf)
        rows = [buf[0]] * (self.horizon - n) + list(buf)
        pad = np.arange(self.horizon) < self.horizon - n
        return np.stack(rows), pad

    def build_batch(self, obs: Mapping[str, Any], dead: Iterable[str] = ()) -> dict[str, Any]:
        """One observation -> a normalised batch of 1 (updates the past-window buffers)."""
        dead = set(dead)
        unknown = dead - set(self.modalities)
        if unknown:
            raise KeyError(f"dead={sorted(unknown)} names no stream of this policy; streams: {', '.join(self.modalities) or '(none)'}")
        if "observation.state" not in obs:
            raise KeyError("observation needs 'observation.state'")
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))[None]  # noqa: E731
        raw: dict[str, Any] = {"observation.state": t(obs["observation.state"]), "task": [str(obs.get("task", ""))]}
        cfg = self.model.config
        if cfg.backbone == "lowdim" and cfg.backbone_kwargs.get("env_dim"):
            if "observation.environment_state" not in obs:
                raise KeyError("this policy's lowdim backbone needs 'observation.environment_state'")
            raw["observation.environment_state"] = t(obs["observation.environment_state"])
        for k, v in obs.items():
            if k.startswith("observation.images.") or k in ("observation.vlm_features", "observation.vlm_mask"):
                x = torch.as_tensor(np.asarray(v))[None]
                if k.startswith("observation.images.") and x.dtype == torch.uint8:
                    x = x.permute(0, 3, 1, 2).float() / 255.0  # [1, h, w, 3] -> [1, 3, h, w] in [0, 1]
                raw[k] = x
        for m in self.modalities:
            key = f"observation.{m}"
            if key not in obs:
                if m not in dead:
                    raise KeyError(f"observation has no '{key}'; pass dead=('{m}',) if the sensor failed")
                frame = np.zeros(cfg.modality_dims[self.modalities.index(m)], dtype=np.float32)
            else:
                frame = np.asarray(obs[key], dtype=np.float32).reshape(-1)
            past, pad = self._window(m, frame)
            raw[f"{key}.past"] = t(past)
            raw[f"{key}.past_is_pad"] = torch.from_numpy(pad)[None]
            raw[f"{key}.present"] = torch.tensor([m not in dead])
        batch = self.normalizer(raw)
        return {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()}

    @torch.no_grad()
    def predict_action(self, obs: Mapping[str, Any], dead: Iterable[str] = ()) -> PolicyOutput:
        batch = self.build_batch(obs, dead)
        s = self.model.sample(batch, generator=self._generator, num_steps=self.num_steps, capture=self.capture)
        actions = self.normalizer.unnormalize_key("action", s.actions.float())[0]
        futures = {}
        for m, f in (s.futures or {}).items():
            futures[m] = self.normalizer.unnormalize_key(f"observation.{m}", f.float())[0].cpu().numpy()
        attention = None
        if s.attention:
            attention = torch.stack([a[0] for a in s.attention]).float().cpu().numpy()  # [L, N, M, M]
        return PolicyOutput(actions.cpu().numpy().astype(np.float32), futures, attention, list(s.members))
