"""Windowed samples at frame t: the action chunk A_t and the past/future window of each modality.

In this module H is the *horizon* (chunk / window length), not a head dim.  For a frame t
of an episode spanning dataset rows [lo, hi):

    action chunk   A_t        = a_t .. a_{t+H-1}          "action" [B, H, A], "action_is_pad" [B, H]
    past window    m_{t-H+1:t} = m_{t-H+1} .. m_t          "observation.m.past" [B, H, d]  (last row = t)
    future window  m_{t+1:t+H} = m_{t+1} .. m_{t+H}        "observation.m.future" [B, H, d]

Rows outside [lo, hi) are padding: they repeat the nearest frame of the same episode (never a
frame of the neighbouring episode) and are flagged True in the matching ``*_is_pad`` mask.
The values here are raw; ``moss_core.data.normalize.Normalizer`` normalises them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from moss_core.data.lerobot import DatasetError, LeRobotDataset

STATE_KEY = "observation.state"
ACTION_KEY = "action"
ENV_KEY = "observation.environment_state"


def window_rows(t: np.ndarray, lo: np.ndarray, hi: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t, lo, hi [B]; offsets [H] -> (rows [B, H] clamped into [lo, hi), is_pad [B, H])."""
    rows = t[:, None] + offsets[None, :]
    is_pad = (rows < lo[:, None]) | (rows >= hi[:, None])
    return np.clip(rows, lo[:, None], hi[:, None] - 1), is_pad


@dataclass
class WindowedDataset:
    """Samples of ``dataset`` for a model of horizon H.

    modalities: physical modality names m (dataset keys ``observation.<m>``).
    images:     camera keys (``observation.images.<cam>``) to return as [B, 3, h, w] in [0, 1].
    vectors:    float keys returned at frame t as [B, d] (a backbone's vector inputs).
    use_env:    also return ``observation.environment_state`` (same as listing it in ``vectors``).
    """

    dataset: LeRobotDataset
    horizon: int
    modalities: list[str]
    images: list[str] = field(default_factory=list)
    use_env: bool = False
    vectors: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.use_env and ENV_KEY not in self.vectors:
            self.vectors = [*self.vectors, ENV_KEY]
        if self.horizon < 1:
            raise DatasetError(f"horizon must be >= 1, got {self.horizon}")
        bounds = self.dataset.episode_bounds()  # [E, 2]
        ep = self.dataset.episode_index
        order = {int(e["episode_index"]): i for i, e in enumerate(self.dataset.episodes)}
        rows = np.array([order[int(e)] for e in ep], dtype=np.int64) if len(ep) else np.zeros(0, np.int64)
        self.lo = bounds[rows, 0] if len(ep) else rows
        self.hi = bounds[rows, 1] if len(ep) else rows
        H = self.horizon
        self._chunk = np.arange(H)  # a_t .. a_{t+H-1}
        self._past = np.arange(-H + 1, 1)  # m_{t-H+1} .. m_t
        self._future = np.arange(1, H + 1)  # m_{t+1} .. m_{t+H}

    def __len__(self) -> int:
        return self.dataset.num_frames

    def batch(self, t: np.ndarray) -> dict[str, object]:
        """Raw batch at frames t [B] (dataset row indices) -> dict of tensors (+ "task" list[str])."""
        t = np.asarray(t, dtype=np.int64)
        lo, hi = self.lo[t], self.hi[t]
        arrays = self.dataset.arrays
        out: dict[str, object] = {}
        out[STATE_KEY] = torch.from_numpy(arrays[STATE_KEY][t].astype(np.float32))
        rows, pad = window_rows(t, lo, hi, self._chunk)
        out[ACTION_KEY] = torch.from_numpy(arrays[ACTION_KEY][rows].astype(np.float32))
        out["action_is_pad"] = torch.from_numpy(pad)
        for m in self.modalities:
            key = f"observation.{m}"
            for name, offsets in (("past", self._past), ("future", self._future)):
                rows, pad = window_rows(t, lo, hi, offsets)
                out[f"{key}.{name}"] = torch.from_numpy(arrays[key][rows].astype(np.float32))
                out[f"{key}.{name}_is_pad"] = torch.from_numpy(pad)
            out[f"{key}.present"] = torch.ones(len(t), dtype=torch.bool)
        for key in self.vectors:
            out[key] = torch.from_numpy(arrays[key][t].astype(np.float32))
        for cam in self.images:
            imgs = np.stack([self.dataset.image(cam, int(i)) for i in t])  # [B, h, w, c] uint8
            out[cam] = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255.0
        out["task"] = [self.dataset.task(int(i)) for i in t]
        return out
