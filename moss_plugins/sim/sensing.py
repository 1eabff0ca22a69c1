"""Sensor adapters: how a modality reads its signal out of a running simulator.

A modality names its adapter per simulator family in its spec
(``ModalitySpec(sensors={"robosuite": "pkg.mod:Factory"})``).  The env builds one adapter per
modality with ``spec.sensor_adapter("robosuite")(env)`` where ``env`` is the robosuite
environment, calls ``reset()`` after every episode reset and ``read()`` after every control step.

Third-party adapters subclass :class:`SensorAdapter` (or just follow its three members).
"""

from __future__ import annotations

import numpy as np


class SensorAdapter:
    """Reads one modality from a robosuite env.

    dim:     channels per reading (must equal the modality spec's ``dim``).
    reset(): called after each episode reset (clear filters, re-resolve ids).
    read():  the current reading, ``np.ndarray [dim] float32``.
    """

    dim: int = 0

    def __init__(self, env) -> None:
        self.env = env

    def reset(self) -> None:
        pass

    def read(self) -> np.ndarray:
        raise NotImplementedError


def check_reading(name: str, value: np.ndarray, dim: int) -> np.ndarray:
    """A reading as float32 [dim]; errors name the modality, the shape and NaNs."""
    value = np.asarray(value, dtype=np.float32).reshape(-1)
    if value.shape != (dim,):
        raise ValueError(f"sensor adapter for '{name}' returned shape {value.shape}, expected ({dim},)")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"sensor adapter for '{name}' returned a non-finite reading")
    return value
