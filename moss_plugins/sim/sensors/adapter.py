"""Sensor adapters: how a modality reads its signal out of a running simulator.

A modality names its adapter per simulator family in its spec
(``ModalitySpec(sensors={"robosuite": "pkg.mod:Factory"})``).  The env builds one adapter per
modality with ``spec.sensor_adapter("robosuite")(env)`` where ``env`` is the robosuite
environment, calls ``reset()`` after every episode reset and ``read()`` after every control step.

Third-party adapters subclass :class:`SensorAdapter` (or just follow its three members).
"""

from __future__ import annotations

import numpy as np

from moss_core.specs import SpecError


class SensorAdapterError(SpecError):
    """A modality's sensor adapter is missing, cannot be imported, or raised; the message names the
    modality, the plugin package that registered it and the adapter's "module:attr"."""


def describe(modality: str, family: str = "robosuite") -> str:
    """ "modality 'x' (package p, adapter mod:Cls)" for error messages."""
    from moss_core.registry import REGISTRY

    try:
        entry = REGISTRY.entry("modalities", modality)
    except Exception:
        return f"modality '{modality}'"
    target = entry.obj.sensors.get(family, "none")
    return f"modality '{modality}' (package {entry.package}, {family} adapter {target})"


def build_adapter(modality: str, spec, env, family: str = "robosuite"):
    """``spec.sensor_adapter(family)(env)``, failures as one SensorAdapterError naming the plugin."""
    if family not in spec.sensors:
        raise SensorAdapterError(
            f"{describe(modality, family)} cannot be simulated: its spec names no '{family}' sensor adapter "
            f"(sensors={{{', '.join(sorted(spec.sensors))}}}); add sensors={{'{family}': 'pkg.module:Adapter'}}")
    try:
        adapter = spec.sensor_adapter(family)(env)
    except Exception as exc:
        raise SensorAdapterError(f"sensor adapter of {describe(modality, family)} failed to load: "
                                 f"{type(exc).__name__}: {exc}") from exc
    dim = getattr(adapter, "dim", None)
    if dim != spec.dim:
        raise SensorAdapterError(f"sensor adapter of {describe(modality, family)} has dim {dim}, "
                                 f"the modality spec declares {spec.dim}")
    return adapter


def call_adapter(modality: str, method, *args):
    """Run ``adapter.reset/read/substep``; an exception becomes one SensorAdapterError naming the plugin."""
    try:
        return method(*args)
    except SensorAdapterError:
        raise
    except Exception as exc:
        raise SensorAdapterError(f"sensor adapter of {describe(modality)} raised in {method.__name__}(): "
                                 f"{type(exc).__name__}: {exc}") from exc


class SensorAdapter:
    """Reads one modality from a robosuite env.

    dim:      channels per reading (must equal the modality spec's ``dim``).
    reset():  called after each episode reset (clear filters, re-resolve ids).
    read():   the current reading, ``np.ndarray [dim] float32``.

    Built-in adapters implement ``sample()`` (the instantaneous value) and set
    ``average_substeps = True``: the env then calls ``substep()`` after every physics substep
    and ``read()`` returns the mean over the control step, like a sensor with an anti-aliasing
    low-pass at the control rate (contacts chatter faster than 20 Hz; a snapshot would alias).
    A third-party adapter may just override ``read()``.
    """

    dim: int = 0
    average_substeps: bool = False

    def __init__(self, env) -> None:
        self.env = env
        self._sum: np.ndarray | None = None
        self._count = 0
        self.reset()  # an adapter is usable as built: the same lookups as after an episode reset

    def reset(self) -> None:
        self._sum, self._count = None, 0

    def sample(self) -> np.ndarray:
        raise NotImplementedError(f"{type(self).__name__} implements neither sample() nor read()")

    def substep(self) -> None:
        if self.average_substeps:
            x = np.asarray(self.sample(), dtype=np.float64)
            self._sum = x if self._sum is None else self._sum + x
            self._count += 1

    def read(self) -> np.ndarray:
        if self._count:
            mean = self._sum / self._count
            self._sum, self._count = None, 0
            return mean.astype(np.float32)
        return np.asarray(self.sample(), dtype=np.float32)


def saturate(spec, value: np.ndarray) -> np.ndarray:
    """``value [dim]`` clipped to the device's range (``spec.range``, a SensorRange); unchanged when None."""
    if spec.range is None:
        return value
    bound = np.asarray(spec.range.bounds(spec.dim), dtype=value.dtype)
    return np.clip(value, -bound, bound)


def check_reading(name: str, value: np.ndarray, dim: int) -> np.ndarray:
    """A reading as float32 [dim]; errors name the modality, the shape and NaNs."""
    value = np.asarray(value, dtype=np.float32).reshape(-1)
    if value.shape != (dim,):
        raise ValueError(f"sensor adapter for '{name}' returned shape {value.shape}, expected ({dim},)")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"sensor adapter for '{name}' returned a non-finite reading")
    return value
