"""Checks a dataset against what a run asks of it, before any training step or file write.

Each failure is a DatasetError naming the key (and for bad values the episode and frame):
    - a requested key (state, action, modality, environment state, camera) the dataset lacks,
    - a feature shape disagreeing with the embodiment (state dim, action dim, sensor dim),
    - NaN / inf in a numeric column.
"""

from __future__ import annotations

import numpy as np

from moss_core.data.lerobot import DatasetError, LeRobotDataset
from moss_core.specs import EmbodimentSpec


def required_keys(modalities: list[str], use_env: bool, images: list[str]) -> list[str]:
    keys = ["observation.state", "action"] + [f"observation.{m}" for m in modalities]
    if use_env:
        keys.append("observation.environment_state")
    return keys + list(images)


def check_keys(features: dict, keys: list[str], root) -> None:
    for key in keys:
        if key not in features:
            raise DatasetError(
                f"dataset {root} has no feature '{key}' (requested by the recipe); its features: "
                f"{', '.join(sorted(features))}"
            )


def check_shapes(features: dict, embodiment: EmbodimentSpec, modalities: list[str]) -> None:
    expect = {"observation.state": embodiment.state.dim, "action": embodiment.action.dim}
    for m in modalities:
        if m not in embodiment.sensors:
            raise DatasetError(
                f"embodiment '{embodiment.name}' has no sensor for modality '{m}'; its sensors: "
                f"{', '.join(sorted(embodiment.sensors)) or '(none)'}"
            )
        expect[f"observation.{m}"] = embodiment.sensor_dim(m)
    for key, dim in expect.items():
        shape = list(features[key]["shape"])
        if shape != [dim]:
            raise DatasetError(
                f"feature '{key}' has shape {shape} in the dataset, embodiment '{embodiment.name}' "
                f"expects [{dim}]"
            )


def check_finite(ds: LeRobotDataset, keys: list[str]) -> None:
    for key in keys:
        x = ds.arrays.get(key)
        if x is None or not np.issubdtype(x.dtype, np.floating):
            continue
        bad = ~np.isfinite(x.reshape(len(x), -1)).all(axis=1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DatasetError(
                f"non-finite value (NaN/inf) in '{key}' at episode {int(ds.episode_index[row])}, frame "
                f"{int(ds.frame_index[row])} (dataset row {row}; {int(bad.sum())} bad frames in all)"
            )


def validate(ds: LeRobotDataset, embodiment: EmbodimentSpec, modalities: list[str], use_env: bool,
             images: list[str]) -> None:
    keys = required_keys(modalities, use_env, images)
    check_keys(ds.features, keys, ds.root)
    check_shapes(ds.features, embodiment, modalities)
    check_finite(ds, keys)
