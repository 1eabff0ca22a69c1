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
from moss_core.io import CheckpointError
from moss_core.model_files import load_model_files, read_model_files


class ObservationError(ValueError):
    """An observation the policy cannot use: wrong size, not numbers, NaN/inf; names the key (one line)."""


def observation_vector(key: str, value: Any, dim: int | None, hint: str = "") -> np.ndarray:
    """``value`` as a finite float32 vector [dim]; anything else is an ObservationError naming ``key``."""
    try:
        x = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError):
        raise ObservationError(f"'{key}' is not numeric (got {type(value).__name__})") from None
    if dim is not None and dim > 0 and x.size != dim:
        raise ObservationError(f"'{key}' has {x.size} values (shape {list(x.shape)}), the policy expects {dim}")
    x = x.reshape(-1)
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise ObservationError(f"'{key}' holds NaN/inf at channel(s) {bad[:8].tolist()}{hint}")
    return x


@dataclass
class PolicyOutput:
    actions: np.ndarray  # [H, A] float32, un-normalised
    futures: dict[str, np.ndarray] = field(default_factory=dict)  # {m: [H, d]} un-normalised
    attention: np.ndarray | None = None  # [L, N, M, M] attention mass between members
    members: list[str] = field(default_factory=list)


class MossPolicy:
    NOISE_MODES = ("call", "episode")

    def __init__(self, model: torch.nn.Module, normalizer: Normalizer, device: str | torch.device = "cpu",
                 num_steps: int | None = None, seed: int = 0, capture: bool = False, source: Path | None = None,
                 noise: str = "call"):
        if noise not in self.NOISE_MODES:
            raise ValueError(f"noise must be one of {', '.join(self.NOISE_MODES)}, got {noise!r}")
        self.noise = noise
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
        files = read_model_files(path)
        if "processor" not in files.config:
            raise CheckpointError(f"{files.folder}/config.json has no 'processor' (normalisation stats); "
                                  "not a moss train checkpoint")
        model = load_model_files(files, fused_streams)
        seed = int(files.config.get("recipe", {}).get("seed", 0))
        return cls(model, Normalizer.from_dict(files.config["processor"]), device=device, seed=seed,
                   source=files.folder, **kwargs)

    def reset(self, seed: int | None = None) -> None:
        """Start of an episode: forget the past windows, restart the sampling noise.

        ``seed`` (e.g. the episode's env seed) gives each episode its own noise stream, drawn
        from (policy seed, seed); without it every episode restarts the policy seed's stream.
        With ``noise="episode"`` every re-plan of the episode starts the flow from the *same*
        noise x_0 (eps ~ N(0, I)): the sampled chunk is then a deterministic function of the
        observation, so where the demonstrations are multimodal (a guess of a hidden value:
        left or right) successive re-plans keep to one mode instead of re-drawing it each chunk."""
        self._past: dict[str, deque[np.ndarray]] = {m: deque(maxlen=self.horizon) for m in self.modalities}
        if seed is None:
            self._episode_seed = int(self.seed)
        else:
            self._episode_seed = int(np.random.SeedSequence([int(self.seed), int(seed)]).generate_state(1)[0])
        self._generator.manual_seed(self._episode_seed)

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
        """One observation -> a normalised batch of 1 (updates the past-window buffers).

        Every input is checked before any state changes: key, size and finiteness, so a bad
        frame raises ObservationError and never enters a past window.  A ``dead`` sensor's
        reading is never read: its stream sees zeros and is masked out.
        """
        dead = set(dead)
        unknown = dead - set(self.modalities)
        if unknown:
            raise KeyError(f"dead={sorted(unknown)} names no stream of this policy; streams: {', '.join(self.modalities) or '(none)'}")
        if "observation.state" not in obs:
            raise KeyError("observation needs 'observation.state'")
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float32))[None]  # noqa: E731
        cfg = self.model.config
        state = observation_vector("observation.state", obs["observation.state"], cfg.state_dim or None)
        raw: dict[str, Any] = {"observation.state": t(state), "task": [str(obs.get("task", ""))]}
        for inp in self.model.backbone.inputs():  # what the backbone declares it reads
            if inp.key not in obs:
                if inp.required:
                    raise KeyError(f"this policy's {cfg.backbone} backbone needs '{inp.key}'")
                continue
            if inp.kind == "vector":
                size = int(np.prod(inp.shape)) if inp.shape and -1 not in inp.shape else None
                raw[inp.key] = t(observation_vector(inp.key, obs[inp.key], size).reshape(inp.shape or (-1,)))
                continue
            x = torch.as_tensor(np.asarray(obs[inp.key]))[None]
            if x.is_floating_point() and not bool(torch.isfinite(x).all()):
                raise ObservationError(f"'{inp.key}' holds NaN/inf")
            if inp.kind == "image" and x.dtype == torch.uint8:
                x = x.permute(0, 3, 1, 2).float() / 255.0  # [1, h, w, 3] -> [1, 3, h, w] in [0, 1]
            raw[inp.key] = x
        frames: dict[str, np.ndarray | None] = {}
        for m, d in zip(self.modalities, cfg.modality_dims):
            key = f"observation.{m}"
            if m in dead:
                frames[m] = None  # the reading, if any, is never read
            elif key not in obs:
                raise KeyError(f"observation has no '{key}'; pass dead=('{m}',) if the sensor failed")
            else:
                frames[m] = observation_vector(key, obs[key], int(d), f"; pass dead=('{m}',) if the sensor failed")
        for m, d in zip(self.modalities, cfg.modality_dims):  # all checked: now the windows move
            key = f"observation.{m}"
            if frames[m] is None:
                self._past[m].clear()  # m_{t-H+1:t} of a failed sensor is all padding, zeros
                past, pad = np.zeros((self.horizon, int(d)), np.float32), np.ones(self.horizon, bool)
            else:
                past, pad = self._window(m, frames[m])
            raw[f"{key}.past"] = t(past)
            raw[f"{key}.past_is_pad"] = torch.from_numpy(pad)[None]
            raw[f"{key}.present"] = torch.tensor([m not in dead])
        batch = self.normalizer(raw)
        return {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in batch.items()}

    @torch.no_grad()
    def predict_action(self, obs: Mapping[str, Any], dead: Iterable[str] = (), prefix: Any = None) -> PolicyOutput:
        """One chunk [H, A] for ``obs``.  ``prefix`` [k, A] (un-normalised, k <= H): actions already
        committed for the next k steps (the previous chunk's, not yet executed); the chunk is
        inpainted from them (real-time chunking) and starts with them.  None or k = 0: plain sampling."""
        prefix_actions = None
        if prefix is not None:
            p = np.asarray(prefix, dtype=np.float32)
            A = int(self.model.config.action_dim)
            if p.ndim != 2 or p.shape[1] != A or len(p) > self.horizon or not np.isfinite(p).all():
                raise ObservationError(f"prefix must be finite [k, {A}] actions with k <= {self.horizon}, "
                                       f"got shape {list(p.shape)}")
            if len(p):
                prefix_actions = self.normalizer.normalize_key("action", torch.from_numpy(p))[None].to(self.device)
        batch = self.build_batch(obs, dead)
        if self.noise == "episode":
            self._generator.manual_seed(self._episode_seed)  # the same x_0 at every re-plan
        s = self.model.sample(batch, generator=self._generator, num_steps=self.num_steps, capture=self.capture,
                              prefix_actions=prefix_actions)
        actions = self.normalizer.unnormalize_key("action", s.actions.float())[0]
        futures = {}
        for m, f in (s.futures or {}).items():
            futures[m] = self.normalizer.unnormalize_key(f"observation.{m}", f.float())[0].cpu().numpy()
        attention = None
        if s.attention:
            attention = torch.stack([a[0] for a in s.attention]).float().cpu().numpy()  # [L, N, M, M]
        return PolicyOutput(actions.cpu().numpy().astype(np.float32), futures, attention, list(s.members))
