"""Embodiment specs shipped as TOML data, and the loader.

Each ``<name>.toml`` beside this file is registered under ``moss.embodiments`` by
pyproject.toml (``franka = "embodiments:franka"``); the attribute is read from its file on
first access, so importing this package reads nothing.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from moss_core.specs import EmbodimentSpec

_CACHE: dict[str, EmbodimentSpec] = {}


def shipped() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))


def load(name_or_path: str | Path) -> EmbodimentSpec:
    """A registered embodiment name or a path to a TOML file."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or Path(text).is_file():
        return EmbodimentSpec.from_toml(text)
    from moss_core.registry import REGISTRY

    return REGISTRY.get("embodiments", text)


def __getattr__(name: str) -> EmbodimentSpec:
    if name.startswith("__"):
        raise AttributeError(name)
    if name not in _CACHE:
        res = resources.files(__name__) / f"{name}.toml"
        if not res.is_file():
            raise AttributeError(f"no shipped embodiment '{name}'")
        _CACHE[name] = EmbodimentSpec.from_toml(Path(str(res)))
    return _CACHE[name]
