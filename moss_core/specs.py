"""Specs: what a modality and an embodiment declare.  Frozen dataclasses, no torch state.

A third-party modality needs nothing more than

    proximity = ModalitySpec(name="proximity", dim=4)

and an entry point ``[project.entry-points."moss.modalities"] proximity = "my_pkg:proximity"``.
It then gets the default encoder (past window ``[B, H, dim] -> tokens [B, T, D]``) and the
default prediction head (tokens ``[B, H, D] -> future velocity [B, H, dim]``).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from torch import nn

# (dim, width, horizon) -> module mapping past window [B, H, dim] to tokens [B, T, width]
EncoderFactory = Callable[[int, int, int], nn.Module]
# (width, dim, horizon) -> module mapping stream tokens [B, H, width] to velocity [B, H, dim]
HeadFactory = Callable[[int, int, int], nn.Module]


class SpecError(ValueError):
    """A spec that disagrees with itself or with another spec; the message names both sides."""


@dataclass(frozen=True)
class SensorRange:
    """What a physical sensor can report: each channel saturates at +-saturation.

    saturation: one bound for every channel, or one per channel (len == the modality's dim),
                in ``units``; a real device clips there (an AnySkin unit, a joint torque sensor).
    units:      the unit of the bound ("N", "N m"); equal to the modality's ``units`` when both are set.

    Readings are clipped to [-saturation, +saturation] where a simulator produces them
    (``moss_plugins.sim.sensors.adapter.saturate``), so training data looks like the device.
    """

    saturation: float | tuple[float, ...]
    units: str = ""

    def __post_init__(self) -> None:
        values = self.saturation if isinstance(self.saturation, tuple) else (self.saturation,)
        if not values or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 for v in values):
            raise SpecError(f"SensorRange saturation must be a positive number or a tuple of them, got {self.saturation!r}")

    def bounds(self, dim: int) -> tuple[float, ...]:
        """Per-channel saturation, ``[dim]``."""
        if isinstance(self.saturation, tuple):
            if len(self.saturation) != dim:
                raise SpecError(f"SensorRange has {len(self.saturation)} saturation values for dim {dim}")
            return tuple(float(v) for v in self.saturation)
        return (float(self.saturation),) * dim


@dataclass(frozen=True)
class ModalitySpec:
    """One physical sensing modality.

    name:       registry name, also the dataset key suffix (``observation.<name>``).
    dim:        channels per time step, d_i.
    encoder:    factory for the past-window encoder (default: per-step MLP + position).
    head:       factory for the future-prediction head (default: LayerNorm + linear).
    units:      physical unit of the signal, for tables and plots ("N", "N m", ...).
    channel_names: optional per-channel labels (len == dim).
    normalization: "mean_std" (default), "min_max" or "identity"; applied by the data
                processor, never inside the model.
    sensors:    embodiment-family -> "module:attr" of a sensor adapter factory, imported
                only when a simulator or robot asks for it (e.g. {"robosuite": "..."}).
    range:      optional :class:`SensorRange`, the device's saturation (and its units); None
                when the signal has no physical bound worth modelling.
    """

    name: str
    dim: int
    encoder: EncoderFactory | None = None
    head: HeadFactory | None = None
    units: str = ""
    channel_names: tuple[str, ...] | None = None
    normalization: str = "mean_std"
    sensors: Mapping[str, str] = field(default_factory=dict)
    description: str = ""
    range: SensorRange | None = None

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise SpecError(f"modality name '{self.name}' must be a Python identifier")
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim <= 0:
            raise SpecError(f"modality '{self.name}': dim must be a positive int, got {self.dim!r}")
        if self.channel_names is not None and len(self.channel_names) != self.dim:
            raise SpecError(
                f"modality '{self.name}': {len(self.channel_names)} channel_names for dim {self.dim}"
            )
        if self.normalization not in ("mean_std", "min_max", "identity"):
            raise SpecError(
                f"modality '{self.name}': normalization '{self.normalization}' not in mean_std, min_max, identity"
            )
        if self.range is not None:
            if not isinstance(self.range, SensorRange):
                raise SpecError(f"modality '{self.name}': range must be a SensorRange, got {type(self.range).__name__}")
            try:
                self.range.bounds(self.dim)
            except SpecError as exc:
                raise SpecError(f"modality '{self.name}': {exc}") from None
            if self.range.units and self.units and self.range.units != self.units:
                raise SpecError(f"modality '{self.name}': range units '{self.range.units}' differ from units '{self.units}'")

    @property
    def key(self) -> str:
        """Dataset / observation key, LeRobot style."""
        return f"observation.{self.name}"

    def make_encoder(self, width: int, horizon: int, dim: int | None = None) -> nn.Module:
        """Past-window encoder; ``dim`` overrides self.dim for a sensor carrying several
        instances (2 hands x 6-d force = 12)."""
        from moss_core.encoders import StepEncoder

        factory = self.encoder or StepEncoder
        return factory(dim or self.dim, width, horizon)

    def make_head(self, width: int, horizon: int, dim: int | None = None) -> nn.Module:
        from moss_core.encoders import LinearHead

        factory = self.head or LinearHead
        return factory(width, dim or self.dim, horizon)

    def sensor_adapter(self, family: str):
        """Import and return the sensor adapter factory for ``family`` (e.g. "robosuite")."""
        if family not in self.sensors:
            raise SpecError(
                f"modality '{self.name}' has no sensor adapter for '{family}'; it has: "
                f"{', '.join(sorted(self.sensors)) or '(none)'}"
            )
        import importlib

        module, _, attr = self.sensors[family].partition(":")
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj


def _positive_int(value: Any, where: str, key: str) -> int:
    """A TOML dim/size: an integer > 0 (not a bool, float or string), else one line naming file and key."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise SpecError(f"{where}: {key} must be a positive integer, got {value!r}")
    return value


def _table(value: Any, where: str, key: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise SpecError(f"{where}: {key} must be a table, got {value!r}")
    return value


@dataclass(frozen=True)
class ActionSpec:
    dim: int
    kind: str = "absolute_joint_position"
    names: tuple[str, ...] | None = None


@dataclass(frozen=True)
class StateSpec:
    dim: int
    names: tuple[str, ...] | None = None


@dataclass(frozen=True)
class CameraSpec:
    name: str
    height: int
    width: int


@dataclass(frozen=True)
class SensorSpec:
    """A physical sensor the robot carries; its key is the modality it feeds."""

    modality: str
    dim: int
    rate_hz: float | None = None
    description: str = ""


@dataclass(frozen=True)
class EmbodimentSpec:
    name: str
    action: ActionSpec
    state: StateSpec
    cameras: tuple[CameraSpec, ...] = ()
    sensors: Mapping[str, SensorSpec] = field(default_factory=dict)
    fps: float = 20.0
    family: str = "real"  # "real" or a simulator family ("robosuite") selecting sensor adapters
    description: str = ""
    source: str = "<inline>"  # file it was read from

    # -- loading -----------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<inline>") -> "EmbodimentSpec":
        where = f"embodiment file {source}"
        try:
            name = data["name"]
            action = data["action"]
            state = data["state"]
        except KeyError as exc:
            raise SpecError(f"{where}: missing required key {exc.args[0]!r} (need name, [action], [state])") from None
        if not isinstance(name, str) or not name:
            raise SpecError(f"{where}: name must be a non-empty string, got {name!r}")
        dims = {}
        for section, table in (("action", action), ("state", state)):
            table = _table(table, where, f"[{section}]")
            if "dim" not in table:
                raise SpecError(f"{where}: [{section}] needs 'dim'")
            dims[section] = _positive_int(table["dim"], where, f"[{section}] dim")
            names = table.get("names")
            if names is not None and len(names) != dims[section]:
                raise SpecError(f"{where}: [{section}] has dim {table['dim']} but {len(names)} names")
        sensors = {}
        for mod, table in _table(data.get("sensors", {}), where, "[sensors]").items():
            table = _table(table, where, f"[sensors.{mod}]")
            if "dim" not in table:
                raise SpecError(f"{where}: [sensors.{mod}] needs 'dim'")
            sensors[mod] = SensorSpec(
                modality=mod,
                dim=_positive_int(table["dim"], where, f"[sensors.{mod}] dim"),
                rate_hz=table.get("rate_hz"),
                description=table.get("description", ""),
            )
        cameras = []
        for i, c in enumerate(data.get("cameras", [])):
            c = _table(c, where, f"[[cameras]] #{i + 1}")
            if "name" not in c:
                raise SpecError(f"{where}: [[cameras]] #{i + 1} needs 'name'")
            cameras.append(CameraSpec(c["name"], _positive_int(c.get("height"), where, f"[[cameras]] '{c['name']}' height"),
                                      _positive_int(c.get("width"), where, f"[[cameras]] '{c['name']}' width")))
        fps = data.get("fps", 20.0)
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
            raise SpecError(f"{where}: fps must be a positive number, got {fps!r}")
        return cls(
            name=name,
            action=ActionSpec(
                dim=dims["action"],
                kind=action.get("kind", "absolute_joint_position"),
                names=tuple(action["names"]) if "names" in action else None,
            ),
            state=StateSpec(dim=dims["state"], names=tuple(state["names"]) if "names" in state else None),
            cameras=tuple(cameras),
            sensors=sensors,
            fps=float(fps),
            family=data.get("family", "real"),
            description=data.get("description", ""),
            source=source,
        )

    @classmethod
    def from_toml(cls, path: str | Path) -> "EmbodimentSpec":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise SpecError(f"embodiment file {path} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise SpecError(f"embodiment file {path} is not valid TOML: {exc}") from None
        return cls.from_dict(data, source=str(path))

    # -- validation --------------------------------------------------------------------------
    def check_modalities(self, modalities: Mapping[str, ModalitySpec]) -> None:
        """Every requested modality needs a sensor on this robot with the spec's dim.

        The check is dimension-aware per channel group: a sensor may carry an integer number
        of modality instances (openarm_inspire: force 12-d = 2 hands x 6-d).
        """
        for name, spec in modalities.items():
            if name not in self.sensors:
                raise SpecError(
                    f"embodiment '{self.name}' has no sensor for modality '{name}'; its sensors: "
                    f"{', '.join(sorted(self.sensors)) or '(none)'}"
                )
            sensor_dim = self.sensors[name].dim
            if sensor_dim != spec.dim and sensor_dim % spec.dim != 0:
                raise SpecError(
                    f"dimension mismatch for '{name}': embodiment '{self.name}' sensor has dim {sensor_dim}, "
                    f"modality spec declares dim {spec.dim} (sensor dim must equal it or be a multiple)"
                )

    def sensor_dim(self, modality: str) -> int:
        return self.sensors[modality].dim

    def instances(self, modality: str, spec: ModalitySpec) -> int:
        """How many copies of ``spec`` the sensor carries (2 hands x 6-d force -> 2)."""
        return self.sensors[modality].dim // spec.dim

    @property
    def num_camera_pixels(self) -> int:
        return sum(c.height * c.width for c in self.cameras)

