"""The data processor's normaliser: dataset stats in, normalised batches out (and back).

Modes per feature key (a modality takes its ``ModalitySpec.normalization``):
    mean_std:  x' = (x - mean) / max(std, eps)
    min_max:   x' = 2 (x - min) / max(max - min, eps) - 1        (into [-1, 1])
    identity:  x' = x
The model never normalises; the policy un-normalises actions and predicted futures.
The stats are computed once from the dataset (meta/stats.json) and saved with the
checkpoint (``to_dict``) so evaluation uses exactly the training statistics.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch
from torch import Tensor

from moss_core.data.lerobot import DatasetError, LeRobotDataset, RunningStats

MODES = ("mean_std", "min_max", "identity")
EPS = 1e-6
# batch keys derived from a feature key: the key itself, its windows
SUFFIXES = ("", ".past", ".future")


def _checked(entry: Mapping[str, Any], name: str, key: str, source: str) -> Tensor:
    """One statistic as a flat float32 tensor; missing, non-numeric, NaN/inf or negative std is refused by key."""
    if name not in entry:
        raise DatasetError(f"{source}: '{key}' has no '{name}'")
    try:
        x = np.asarray(entry[name], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DatasetError(f"{source}: '{key}' {name} is not a list of numbers") from None
    bad = np.flatnonzero(~np.isfinite(x) | (x < 0 if name == "std" else False))
    if bad.size:
        raise DatasetError(f"{source}: '{key}' {name} holds {x[bad[0]]} at channel {int(bad[0])} "
                           f"({'must be finite and >= 0' if name == 'std' else 'must be finite'}); recompute the stats")
    return torch.as_tensor(x.astype(np.float32))


class Normalizer:
    """stats {key: {mean, std, min, max}} (lists, shape of one frame), modes {key: mode}."""

    def __init__(self, stats: Mapping[str, Mapping[str, Any]], modes: Mapping[str, str], source: str = "stats"):
        """``source`` names where the stats came from in errors (a stats.json, a checkpoint)."""
        self.modes = dict(modes)
        self.stats: dict[str, dict[str, Tensor]] = {}
        for key, mode in self.modes.items():
            if mode not in MODES:
                raise DatasetError(f"normalization mode '{mode}' for '{key}' not in {', '.join(MODES)}")
            if mode == "identity":
                continue
            if key not in stats:
                raise DatasetError(f"no statistics for '{key}'; stats hold: {', '.join(sorted(stats)) or '(none)'}")
            self.stats[key] = {s: _checked(stats[key], s, key, source) for s in ("mean", "std", "min", "max")}

    @classmethod
    def from_dataset(cls, ds: LeRobotDataset, modes: Mapping[str, str]) -> "Normalizer":
        """Stats from meta/stats.json; a key it lacks is computed from the loaded frames."""
        stats = {}
        for key in modes:
            if key in ds.stats:
                stats[key] = ds.stats[key]
            elif key in ds.arrays:
                stats[key] = RunningStats.of(ds.arrays[key].reshape(len(ds), -1)).to_json()
        return cls(stats, modes, source=f"{ds.root}/meta/stats.json")

    def to_dict(self) -> dict[str, Any]:
        return {"modes": self.modes,
                "stats": {k: {s: v.tolist() for s, v in st.items()} for k, st in self.stats.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Normalizer":
        return cls(d["stats"], d["modes"], source="the checkpoint's processor stats")

    # -- the maps ------------------------------------------------------------------------------
    def normalize_key(self, key: str, x: Tensor) -> Tensor:
        """x [..., d] raw -> normalised, by the stats of feature ``key``."""
        mode = self.modes[key]
        if mode == "identity":
            return x
        st = self.stats[key]
        if mode == "mean_std":
            return (x - st["mean"].to(x)) / st["std"].to(x).clamp_min(EPS)
        return 2 * (x - st["min"].to(x)) / (st["max"] - st["min"]).to(x).clamp_min(EPS) - 1

    def unnormalize_key(self, key: str, x: Tensor) -> Tensor:
        """Inverse of ``normalize_key``."""
        mode = self.modes[key]
        if mode == "identity":
            return x
        st = self.stats[key]
        if mode == "mean_std":
            return x * st["std"].to(x).clamp_min(EPS) + st["mean"].to(x)
        return (x + 1) / 2 * (st["max"] - st["min"]).to(x).clamp_min(EPS) + st["min"].to(x)

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Normalise every batch entry whose key is a known feature (or its .past/.future window)."""
        out = dict(batch)
        for key in self.modes:
            for suffix in SUFFIXES:
                name = key + suffix
                if name in out:
                    out[name] = self.normalize_key(key, out[name])
        return out
